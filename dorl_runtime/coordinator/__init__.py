"""The PPO learner (torch): networks, update, rollouts, the training loop and the trainer
builders of DO-RL and MAPPO; plus flying an exported policy over vectorised worlds
(`evaluators`, torch-free). The policy file and its numpy forward pass live in `policy/`."""
