"""Simulation: the robot, terrain, scene, the MJX env and its MDP terms (observations, rewards, terminations,
gait, control, randomization, mirror symmetry). Imports core only."""
