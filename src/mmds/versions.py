"""Versions of mmds and the libraries that shape its outputs (saved with every run)."""

from __future__ import annotations

import platform
import sys
from importlib import metadata

_TRACKED = (
    "mmds-toolkit",
    "numpy",
    "mujoco",
    "dm-control",
    "torch",
    "lerobot",
    "pyarrow",
    "mcap",
    "mcap-ros2-support",
    "rosbags",
    "gymnasium",
)


def versions() -> dict[str, str]:
    """Installed versions of the packages that determine mmds' outputs."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in _TRACKED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
