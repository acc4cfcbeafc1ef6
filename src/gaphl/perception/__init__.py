"""Perception: the depth camera, the depth / height-map dataset and the U-Net that reconstructs the height
map. Imports sim and core."""
