"""The simulated world: procedural objects, the object catalogue (fixed train/test split), a
PyBullet table-top world with an RGB-D camera, the sensor model, and the `synth` presets that
write BOP-format datasets. Heavy libraries (pybullet, open3d, trimesh) load on first use."""

from app.sim.catalog import ObjectSpec, get_object, is_training_object, list_objects, materialize
from app.sim.scenes import ClutterScene, SceneObject, build_clutter_scene, orbit_camera_poses, sample_camera_poses
from app.sim.sensor import SensorModel
from app.sim.world import Lighting, Render, SimWorld

__all__ = [
    "ClutterScene",
    "Lighting",
    "ObjectSpec",
    "Render",
    "SceneObject",
    "SensorModel",
    "SimWorld",
    "build_clutter_scene",
    "get_object",
    "is_training_object",
    "list_objects",
    "materialize",
    "orbit_camera_poses",
    "sample_camera_poses",
]
