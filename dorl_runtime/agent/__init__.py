"""Drone agent processes: drivers that run the sans-I/O EPOS core (dorl_runtime.epos) over Zenoh."""

# `dorl agent`'s one-line help, here so that `dorl --help` prints it without loading the agent
AGENT_HELP = "Run one agent process (one drone) of a swarm."
