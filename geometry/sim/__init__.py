"""Simulation tools: cameras and rigs, trimesh scenes with ray-cast depth, robot kinematics.

trimesh (extra ``scenes``) and pytorch-kinematics (extra ``kinematics``) are imported only when
a scene or a robot model is built.
"""

from geometry.sim.cameras import Camera, CameraRig, backproject, camera_rig, rotate_about_vertical
from geometry.sim.kinematics import ChunkDiagnostics, IKResult, RobotKinematics, panda_urdf_path
from geometry.sim.scene_data import read_scene_dataset, render_sample, write_scene_dataset
from geometry.sim.scenes import Rendering, Scene, make_tabletop_scene, render

__all__ = [
    "Camera",
    "CameraRig",
    "ChunkDiagnostics",
    "IKResult",
    "Rendering",
    "RobotKinematics",
    "Scene",
    "backproject",
    "camera_rig",
    "make_tabletop_scene",
    "panda_urdf_path",
    "read_scene_dataset",
    "render",
    "render_sample",
    "rotate_about_vertical",
    "write_scene_dataset",
]
