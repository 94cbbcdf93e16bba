"""Grasping: automatic grasp annotation, the Franka Panda in PyBullet, grasp trials.

Modules (imported on use, so annotating a mesh never loads PyBullet):
- `grasping.annotate`: `annotate_grasps(mesh, seed=0, ...) -> list[Grasp]` (antipodal sampling).
- `grasping.io`: `save_grasps(path, grasps)`, `load_grasps(path)` (the architecture-page JSON).
- `grasping.hand`: the Panda hand as boxes in the grasp frame (approach +z, fingers along +-x).
- `grasping.panda`: `Panda(client, T_world_base)`: IK, joint-space motion, gripper force control.
- `grasping.execute`: `plan_grasp`, `execute_plan`, `rehearse_grasp` (one grasp of a posed object).
- `app.studies.grasp_trials`: `run_trials` (scenes from app.sim, poses, statistics) behind `python -m app grasp`.
"""
