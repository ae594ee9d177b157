"""mmds: multi-modal datasets and representation pretraining for visual RL.

The public entry points are re-exported here::

    import mmds
    env = mmds.make_env("dmc:cartpole-swingup", modalities=("rgb", "depth", "events"))
"""

from __future__ import annotations

from importlib import metadata as _metadata

from mmds.errors import MmdsError

try:
    __version__ = _metadata.version("mmds-toolkit")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"


def make_env(*args, **kwargs):
    """Create a multi-modal environment; see :func:`mmds.envs.make_env`."""
    from mmds.envs import make_env as _make_env

    return _make_env(*args, **kwargs)


__all__ = ["MmdsError", "__version__", "make_env"]
