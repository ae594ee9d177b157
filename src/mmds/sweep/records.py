"""Copy a sweep's small, readable records (configs, metrics, summaries, curves, reports; no weights,
data or replay) elsewhere, e.g. into ``docs/experiments/`` (``mmds sweep --record DIR``)."""

from __future__ import annotations

import shutil
from pathlib import Path

RECORDS = ("config.json", "summary.json", "curves.png", "loss.png", "metrics.jsonl", "metrics.csv", "train.jsonl",
           "report.md", "report.csv", "report.json", "encoder.json", "probe.json", "sweep.json")
SKIP = {"data", "replay", "policy", "tensorboard", "datasets", ".mmds"}


def copy_records(src: Path, dst: Path) -> int:
    """Copy the record files under ``src`` to ``dst`` (same layout, report figures too); returns how many."""
    n = 0
    for f in sorted(Path(src).rglob("*")):
        rel = f.relative_to(src)
        keep = f.name in RECORDS or (rel.parts[0] == "report" and f.suffix == ".png")
        if f.is_file() and not f.is_symlink() and keep and not SKIP & set(rel.parts[:-1]):
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dst / rel)
            n += 1
    return n
