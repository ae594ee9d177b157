"""What pass one of ``mmds import`` knows about each mapped topic, frozen: built once by
:mod:`mmds.rosimport.scan` and only read afterwards (by the plan, the description and pass two).

All times are int64 nanoseconds. Every array here is read-only (``writeable`` False): nothing after
pass one can change what pass one saw.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from mmds.rosimport.mapping import TopicMap


def frozen(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only (no copy); returned for chaining."""
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class ImageMeta:
    """An image topic's first image: its kind and size, and the size it is written at."""

    kind: str  # rgb | depth | segmentation
    shape: tuple[int, ...]  # as decoded: (H, W, 3) rgb, (H, W) depth / segmentation
    resize: tuple[int, int] | None = None  # (height, width) written; None: as decoded

    @property
    def out_shape(self) -> tuple[int, ...]:
        """The shape written: ``resize`` with the decoded channels, else the decoded shape."""
        return (*self.resize, *self.shape[2:]) if self.resize else self.shape


@dataclass(frozen=True)
class LowdimRows:
    """A low-dimensional topic's values, one row per message (bag order)."""

    names: tuple[str, ...]  # D names, from the first message
    values: np.ndarray  # (N, D) float64


@dataclass(frozen=True)
class EventRows:
    """An event topic's decoded events, all inside the sensor, on the group's time base."""

    events: np.ndarray  # (M,) EVENT_DTYPE (x, y, t_ns, p), sorted by t_ns
    t: np.ndarray  # (M,) int64: events["t_ns"], contiguous (for searchsorted)
    size: tuple[int, int]  # (height, width) of the sensor, px
    outside: int  # events dropped outside the sensor


@dataclass(frozen=True)
class TopicData:
    """One mapped topic of one bag group after pass one. ``image`` / ``lowdim`` / ``events`` /
    ``camera_info`` is set for its family (``image`` and ``lowdim`` stay None for a topic with no
    message); ``transforms`` for tf topics."""

    map: TopicMap
    times: np.ndarray  # (N,) int64 ns per message (bag order) on the chosen time base
    recv: np.ndarray  # (N,) int64 ns receive times per message (bag order)
    image: ImageMeta | None = None
    lowdim: LowdimRows | None = None
    events: EventRows | None = None
    camera_info: dict | None = None  # decode.camera_info of the first message
    transforms: Mapping[str, list[float]] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def family(self) -> str:
        return self.map.family

    def sample_times(self) -> np.ndarray:
        """(N,) int64 sample times, sorted (an event topic's: one per event)."""
        return self.events.t if self.events is not None else np.sort(self.times)


@dataclass(frozen=True)
class Scan:
    """Pass one of one bag group (one bag with ``split: bag``; all of them with ``split: gap``)."""

    paths: tuple[Path, ...]
    base: str  # header | receive: the clock of every ``times`` and event t_ns here
    topics: Mapping[str, TopicData]  # in the map's order; topics left out are not here
    skipped: tuple[dict, ...] = ()  # {"topic", "type", "reason"} of topics --skip-unknown left out

    @property
    def bag(self) -> str:
        """The group's bags, as error messages and episode records name them."""
        return ", ".join(map(str, self.paths))
