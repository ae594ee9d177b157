"""Camera geometry: intrinsics from MuJoCo's fovy and extrinsics from the simulation.

Conventions (the ROS / OpenCV optical frame, so real and simulated recordings agree):
image x to the right, y down, z forward out of the lens; pixel (u, v) = (column, row)
with the centre of the top-left pixel at (0, 0). ``K`` maps camera-frame points to pixels;
``T_world_camera`` (4x4) maps camera-frame points to world coordinates (metres).
"""

from __future__ import annotations

import numpy as np

from mmds.spec import CameraSpec

# MuJoCo cameras look along -z with y up; the optical frame looks along +z with y down.
_MJ_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])


def camera_name(model, cam_id: int) -> str:
    """The camera's model name, ``cam<id>`` when unnamed, ``free`` for id -1."""
    if cam_id == -1:
        return "free"
    return model.id2name(cam_id, "camera") or f"cam{cam_id}"


def camera_fovy(model, cam_id: int) -> float:
    return float(model.vis.global_.fovy if cam_id == -1 else model.cam_fovy[cam_id])


def camera_extrinsics(physics, cam_id: int) -> np.ndarray:
    """T_world_camera (4x4, optical frame) at the current simulation state."""
    if cam_id == -1:
        raise ValueError("the free camera has no fixed pose in the model")
    T = np.eye(4)
    T[:3, :3] = physics.data.cam_xmat[cam_id].reshape(3, 3) @ _MJ_TO_OPTICAL
    T[:3, 3] = physics.data.cam_xpos[cam_id]
    return T


def pixel_ray(spec: CameraSpec, T_world_camera: np.ndarray, row: float, col: float) -> tuple[np.ndarray, np.ndarray]:
    """World origin and unit direction of the ray through pixel centre (row, col)."""
    K = spec.K
    d_cam = np.array([(col - K[0, 2]) / K[0, 0], (row - K[1, 2]) / K[1, 1], 1.0])
    d_world = T_world_camera[:3, :3] @ d_cam
    return T_world_camera[:3, 3].copy(), d_world / np.linalg.norm(d_world)
