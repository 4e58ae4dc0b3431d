"""Drone agent processes: drivers that run the sans-I/O EPOS core (dorl_runtime.epos) over Zenoh."""
