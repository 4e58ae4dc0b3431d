"""Services that coordinate the swarm from outside the tree (the PPO learner service)."""
