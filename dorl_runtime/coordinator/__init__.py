"""The PPO learner (torch): networks, update, rollouts, the training loop and the trainer
builders of DO-RL and MAPPO; plus the torch-free pieces a drone and an evaluation use (the numpy
policy, `numpy_policy`, and flying it, `evaluators`)."""
