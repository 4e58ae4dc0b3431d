"""The simulated world the drones sense: testbeds, grid, energy, plans, metrics and the env."""
