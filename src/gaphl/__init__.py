"""gaphl: Gait-Adaptive Perceptive Humanoid Locomotion in JAX / MuJoCo-MJX."""

__version__ = "0.1.0"
