"""The built-in demo: record a short multi-modal cartpole episode set and show where it went.

It is the real pipeline on small budgets: ``mmds collect`` (LeRobot v3 + ROS 2 MCAP + raw-event
sidecar) followed by ``mmds view`` of episode 0. Output folder::

    DIR/dataset/                 the dataset (see docs/datasets.md)
    DIR/episode-000000.png       contact sheet of every modality
    DIR/episode-000000.mp4       every modality side by side over the episode
    DIR/demo.json                summary, command line and versions (written last)

Running it again replaces an earlier demo in the same folder.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
from pathlib import Path

from mmds.errors import MmdsError


def run_demo(cfg, progress=None) -> dict:
    """Collect episodes with ``cfg`` (a :class:`~mmds.datasets.collect.CollectConfig` whose ``out``
    is the demo folder; the dataset goes to ``out/dataset``), view episode 0; returns the summary."""
    from mmds.datasets.collect import collect
    from mmds.datasets.layout import write_json_atomic
    from mmds.datasets.view import view
    from mmds.envs import make_env
    from mmds.versions import versions

    out = Path(cfg.out)
    ccfg = dataclasses.replace(cfg, out=str(out / "dataset"), format=("lerobot", "mcap"), resume=False).validate()
    make_env(cfg.env, modalities=cfg.modalities, cameras=cfg.cameras, size=cfg.size, condition=cfg.condition,
             profile=cfg.profile, events=cfg.events)  # every option checked before anything is deleted
    if out.exists() and any(out.iterdir()):
        if not (out / "demo.json").is_file() and not (out / "dataset").is_dir():
            raise MmdsError(f"output folder {out} exists and is not an mmds demo: choose an empty or new --out")
        shutil.rmtree(out)
    summary = collect(ccfg, progress)
    shown = view(out / "dataset", episode=0, out=out)
    result = {"out": str(out.resolve()), "dataset": summary["out"], "episodes": summary["episodes"],
              "frames": summary["frames"], "bytes": summary["bytes"], "seconds": summary["seconds"],
              "contact_sheet": str(Path(shown["contact_sheet"]).resolve()),
              "video": str(Path(shown["video"]).resolve()), "command": sys.argv, "versions": versions()}
    write_json_atomic(out / "demo.json", result)
    return result
