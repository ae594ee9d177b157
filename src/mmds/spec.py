"""The one description of every stream, shared by environments, writers, readers and encoders.

Nothing downstream guesses a modality from a channel count: it reads the stream's spec.
Keys are the LeRobot feature names of DESIGN.md §3 without the ``observation.`` prefix.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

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
