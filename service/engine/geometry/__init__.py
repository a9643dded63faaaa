"""Geometry: rotations and the camera's frames, viewpoint sets on an icosphere, square crops."""
