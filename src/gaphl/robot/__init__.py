"""The Oli-class 31-DoF humanoid: MJCF model and its constants."""
