"""Rigid transforms, depth back-projection and normals, mesh ray casting."""
