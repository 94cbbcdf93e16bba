"""Scanning a new object: fiducial board -> camera poses -> TSDF fusion -> textured mesh.

Modules: `board` (board JSON, OpenCV board, printable image, frames), `detect` (detection and
one-image pose), `poses` (per-frame poses with rejection), `fusion` (VoxelBlockGrid TSDF),
`mesh` (crop, clean, texture, OBJ/PLY), `scan` (the pipeline and its outputs), `synthetic`
(ray-cast test scans), `evaluate` and `measure` (quality against ground truth).
"""
