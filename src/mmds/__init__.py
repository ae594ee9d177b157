"""mmds: multi-modal datasets and representation pretraining for visual RL.

The public entry points are re-exported here::

    import mmds
    env = mmds.make_env("dmc:cartpole-swingup", modalities=("rgb", "depth", "events"))
"""

from __future__ import annotations

import os as _os
import sys as _sys
from importlib import metadata as _metadata

# Every entry point renders headless on a machine without a display: MuJoCo's GL backend is read
# when dm_control / mujoco are first imported, which may happen in any submodule, so pick it here.
if "MUJOCO_GL" not in _os.environ and _sys.platform.startswith("linux") and not (
        _os.environ.get("DISPLAY") or _os.environ.get("WAYLAND_DISPLAY")):
    _os.environ["MUJOCO_GL"] = "egl"

from mmds.errors import MmdsError  # noqa: E402

try:
    __version__ = _metadata.version("mmds-toolkit")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"


def make_env(*args, **kwargs):
    """Create a multi-modal environment; see :func:`mmds.envs.make_env`."""
    from mmds.envs import make_env as _make_env

    return _make_env(*args, **kwargs)


__all__ = ["MmdsError", "__version__", "make_env"]
