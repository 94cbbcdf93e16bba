"""Rigid transforms, the camera model (projection, back-projection) and depth normals, ADD / ADD-S,
mesh ray casting."""
