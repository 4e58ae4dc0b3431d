"""The world service: the simulated swarm's stand-in for physics (`dorl world`).

`core.WorldCore` holds the true traffic of one testbed split, starts episodes, answers each
drone's flight with the readings of its own cell-minutes and records the ground-truth metrics;
it knows nothing of Zenoh or clocks. `service` drives it over Zenoh. A real swarm has neither:
its drones read the street with their cameras.
"""
