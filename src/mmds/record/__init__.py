"""Recording: episodes of a simulated task into a dataset (``mmds collect``).

::

    config.py         CollectConfig: the options of ``mmds collect``
    recorder.py       EpisodeRecorder: one environment + policy, one episode at a time into staging
    local_workers.py  --workers N processes on this machine
    ray_actors.py     --backend ray: recorder actors, shared or object-store staging
    driver.py         collect(): check the folder, record (in-process, workers or Ray), commit, summarise

Every recorder stages an episode through :func:`mmds.datasets.layout.stage_episode` and the
driver commits with :func:`mmds.datasets.layout.commit` (``mmds import`` does the same).
"""

from __future__ import annotations

__all__ = ["CollectConfig", "collect"]


def __getattr__(name: str):
    """``collect`` / ``CollectConfig`` on first use: importing the package (as a Ray
    actor does, before it picks its GPU's EGL device) must not load MuJoCo."""
    if name == "collect":
        from mmds.record.driver import collect

        return collect
    if name == "CollectConfig":
        from mmds.record.config import CollectConfig

        return CollectConfig
    raise AttributeError(f"module 'mmds.record' has no attribute {name!r}")
