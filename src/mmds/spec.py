"""The one description of every stream, shared by environments, writers, readers and encoders.

Nothing downstream guesses a modality from a channel count: it reads the stream's spec.
Keys are the LeRobot feature names of DESIGN.md §3 without the ``observation.`` prefix.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

MODALITIES = ("rgb", "depth", "segmentation", "events", "state", "physics")


@dataclass(frozen=True)
class StreamSpec:
    """One stream: ``key`` (e.g. ``images.fixed``), its modality, per-frame shape and dtype,
    physical unit, how to normalise it for a network, and the camera it comes from."""

    key: str
    modality: str
    shape: tuple[int, ...]
    dtype: str
    unit: str
    normaliser: dict = field(default_factory=dict)
    camera: str | None = None
    names: list[str] | None = None

    @property
    def feature_key(self) -> str:
        """The LeRobot feature name (``observation.<key>``)."""
        return f"observation.{self.key}"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["shape"] = list(self.shape)
        return d


def stream_key(modality: str, camera: str | None = None) -> str:
    """Observation key of a stream: ``images.<cam>``, ``images.<cam>_depth``, ``segmentation.<cam>``,
    ``events.<cam>``, ``state``, ``physics``."""
    if modality == "rgb":
        return f"images.{camera}"
    if modality == "depth":
        return f"images.{camera}_depth"
    if modality in ("segmentation", "events"):
        return f"{modality}.{camera}"
    return modality


@dataclass(frozen=True)
class CameraSpec:
    """A camera as stored in dataset specs: name, MuJoCo id, image size, vertical fov (deg)."""

    name: str
    id: int
    height: int
    width: int
    fovy_deg: float

    @property
    def K(self) -> np.ndarray:
        """3x3 pinhole intrinsics (pixels): fy = (H / 2) / tan(fovy / 2), square pixels."""
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fovy_deg) / 2.0)
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "id": self.id,
            "height": self.height,
            "width": self.width,
            "fovy_deg": self.fovy_deg,
            "K": self.K.tolist(),
            "frame": "optical (x right, y down, z forward)",
        }
