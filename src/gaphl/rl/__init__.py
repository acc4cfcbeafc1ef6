"""Learning: PPO (config, losses, train), networks, checkpoints, recipes, the data-parallel trainer and stage
01's training loop. Imports sim and core."""
