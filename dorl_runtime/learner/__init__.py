"""The learner service of a DO-RL swarm (`dorl learner`): drones' transitions in, versioned
weights out, the PPO trainer of `coordinator/` in between (service.py), with the buffer that
turns transitions into whole episodes (assembly.py)."""
