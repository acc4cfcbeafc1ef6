"""Evaluation: the success protocol, policy rollouts, figures, videos and the native-MuJoCo player. Imports
sim, rl, perception, deploy and core."""
