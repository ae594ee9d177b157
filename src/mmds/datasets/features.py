"""Stream specs -> LeRobot feature dicts, and observations -> LeRobot frames.

Feature names follow DESIGN.md §3: ``observation.<key>`` for every stream, plus ``action``,
``next.reward`` and ``next.done``. RGB is a video (or lossless PNG images), depth a depth-map
video (``info.is_depth_map``, 12-bit lossless HEVC), segmentation int16 arrays, event tensors
float32 arrays (optional: raw events always go to the sidecar), both flattened (see
:func:`_flat`), state float32 with names, physics float64.
"""

from __future__ import annotations

import numpy as np

from mmds.errors import MmdsError
from mmds.spec import StreamSpec

RGB_STORAGE = ("video", "image")


def lerobot_features(streams: list[StreamSpec], action_dim: int, rgb_storage: str = "video",
                     event_tensor: bool = False) -> dict:
    """The ``features`` argument of ``LeRobotDataset.create`` for these streams."""
    if rgb_storage not in RGB_STORAGE:
        raise MmdsError(f"unknown RGB storage {rgb_storage!r}: choose video or image")
    feats: dict = {}
    for s in streams:
        key = s.feature_key
        if s.modality == "rgb":
            feats[key] = {"dtype": rgb_storage, "shape": tuple(s.shape), "names": ["height", "width", "channels"]}
        elif s.modality == "depth":
            feats[key] = {"dtype": "video", "shape": (*s.shape, 1), "names": ["height", "width", "channels"],
                          "info": {"is_depth_map": True}}
        elif s.modality == "segmentation":
            feats[key] = _flat("int16", s.shape)
        elif s.modality == "events":
            if event_tensor:
                feats[key] = _flat("float32", s.shape)
        else:  # state, physics
            feats[key] = {"dtype": s.dtype, "shape": tuple(s.shape), "names": s.names}
    feats["action"] = {"dtype": "float32", "shape": (action_dim,), "names": [f"action[{i}]" for i in range(action_dim)]}
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    return feats


def _flat(dtype: str, shape: tuple[int, ...]) -> dict:
    """Multi-dimensional arrays are stored flattened (lerobot 0.6.1's aggregation cannot write
    Array2D/3D columns); ``info.mmds_shape`` gives the shape to restore (C order)."""
    return {"dtype": dtype, "shape": (int(np.prod(shape)),), "names": None, "info": {"mmds_shape": list(shape)}}


def unflatten(value: np.ndarray, feature: dict) -> np.ndarray:
    """Restore a flattened array feature to its shape (identity for other features)."""
    shape = (feature.get("info") or {}).get("mmds_shape")
    return np.asarray(value).reshape(shape) if shape else np.asarray(value)


def to_frame(obs: dict, action: np.ndarray, reward: float, done: bool, features: dict, task: str) -> dict:
    """One LeRobot frame (``add_frame`` input) from an observation and the step that followed it."""
    frame = {"task": task, "action": np.asarray(action, np.float32),
             "next.reward": np.array([reward], np.float32), "next.done": np.array([done], bool)}
    for key, value in obs.items():
        fkey = f"observation.{key}"
        ft = features.get(fkey)
        if ft is None:
            continue
        if ft.get("info", {}).get("is_depth_map"):
            value = value[..., None]
        elif "mmds_shape" in (ft.get("info") or {}):
            value = value.astype(ft["dtype"]).reshape(-1)
        frame[fkey] = value
    return frame
