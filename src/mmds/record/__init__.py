"""Recording: episodes of a simulated task into a dataset (``mmds collect``).

::

    config.py         CollectConfig: the options of ``mmds collect``
    recorder.py       EpisodeRecorder: one environment + policy, one episode at a time into staging
    local_workers.py  --workers N processes on this machine
    ray_actors.py     --backend ray: recorder actors, shared or object-store staging
    collect.py        collect(): check the folder, record (in-process, workers or Ray), commit, summarise

Every recorder stages an episode through :func:`mmds.datasets.layout.stage_episode` and the
driver commits with :func:`mmds.datasets.layout.commit` (``mmds import`` does the same).
"""

from mmds.record.collect import collect
from mmds.record.config import CollectConfig

__all__ = ["CollectConfig", "collect"]
