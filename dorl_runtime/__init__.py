"""dorl-runtime: DO-RL drone swarms — EPOS collective learning over Zenoh with PPO strategy learning.

Layout (imports flow downwards only):
  env/          the simulated world: traffic testbeds from SUMO, energy, plans, metrics, PettingZoo env
  epos/         the sans-I/O EPOS agent core, cost functions, tree, in-process engine, datasets
  agent/        drivers that run an agent core as an OS process over Zenoh
  coordinator/  services around the swarm (the PPO learner)
  cli/          the `dorl` command
"""

__version__ = "0.1.0"
