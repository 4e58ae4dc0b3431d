"""dorl-runtime: DO-RL drone swarms — EPOS collective learning over Zenoh with PPO strategy learning.

Layout, lowest layer first (a part imports only the parts listed before it; agent/ and
coordinator/ are one layer and independent of each other, as are swarm/ and experiments/):
  config.py, logs.py, atomic.py  the scenario configuration, structured logs, atomic file writes
  env/          the simulated world: traffic testbeds from SUMO, energy, plans, metrics, the
                vectorised worlds the trainer steps
  epos/         the sans-I/O EPOS agent core, cost functions, tree, in-process engine, datasets
  agent/        drivers that run an agent core as an OS process over Zenoh (no torch)
  coordinator/  the PPO learner (torch) and the numpy policy a drone runs
  methods/      the methods compared (greedy, epos, do-rl, mappo): one registry, plan selectors
  swarm/        a whole swarm over Zenoh: router, agents, faults, measurements
  experiments/  the paper's studies: runs, p-values, figures
  cli/          the `dorl` command
"""

__version__ = "0.1.0"
