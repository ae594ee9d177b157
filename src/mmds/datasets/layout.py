"""On-disk layout of an mmds dataset folder, staging of episodes, and the crash-safe commit.

::

    DIR/meta/ data/ videos/           the merged LeRobot v3 dataset (``LeRobotDataset(root=DIR)``)
    DIR/meta/mmds.json                the mmds spec: streams, cameras, condition, config, versions,
                                      command line, and the list of committed episodes
    DIR/events/<cam>/episode-XXXXXX.parquet   raw-event sidecar
    DIR/mcap/episode-XXXXXX.mcap      one ROS 2 MCAP file per episode
    DIR/.mmds/collect.json            resolved collection config (for --resume)
    DIR/.mmds/staging/episode-XXXXXX.partial/   an episode being written (ignored, deleted on resume)
    DIR/.mmds/staging/episode-XXXXXX/ a finished episode not merged yet: its own LeRobot dataset
                                      (``lerobot/``), sidecar files and MCAP file

An episode becomes finished by one atomic rename of its staging folder, after everything in it
was fsynced. Committing merges finished episodes into the main dataset: :mod:`fast_merge`
(same result as lerobot's ``aggregate_datasets``, tested, ~50x faster) writes a new dataset into
``.mmds/merge.tmp``; a journal (``.mmds/swap.json``) then swaps it in
(old ``meta`` out first, new ``meta`` in last), and any later command rolls an interrupted swap
forward. The journal is followed only when it names this dataset's own ``.mmds/merge.tmp`` (a
planted one that points anywhere else is refused before anything is moved or deleted). The
committed episodes are exactly those listed in ``meta/mmds.json``; sidecar and MCAP files are
hard-linked into place before the swap, so a crash leaves at most orphans that
``mmds validate --repair`` removes.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from mmds.datasets import fast_merge
from mmds.datasets.meta import DATASET_FORMAT, parse_episode, parse_meta
from mmds.datasets.sidecar import sidecar_path
from mmds.datasets.untrusted import MAX_MMDS_JSON, MAX_SMALL_JSON, json_bytes, read_capped, strict_json
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.fsio import dir_size, fsync_tree, own_dir, publish_folder, write_bytes_atomic, write_json_atomic

LEROBOT_DIRS = ("data", "videos", "images")


def state_dir(root: Path) -> Path:
    """``ROOT/.mmds``: refused when it is a symbolic link or leaves the dataset (:func:`mmds.fsio.own_dir`)."""
    return own_dir(root, ".mmds")


def staging_dir(root: Path) -> Path:
    return own_dir(root, ".mmds", "staging")


def episode_name(index: int) -> str:
    return f"episode-{index:06d}"


def episode_index(name: str) -> int | None:
    """``episode-000012`` (a file's stem or a folder's name) -> 12; anything else -> None."""
    m = re.fullmatch(r"episode-(\d{6})", name)
    return int(m.group(1)) if m else None


def mmds_json_path(root: Path) -> Path:
    return Path(root) / "meta" / "mmds.json"


def mcap_path(root: Path, index: int) -> Path:
    return Path(root) / "mcap" / f"{episode_name(index)}.mcap"


def dataset_meta(spec: dict, formats: list[str], config: dict, features: list[str], policy: dict | None,
                 versions: dict, **extra) -> dict:
    """The ``meta/mmds.json`` content of a dataset, without its ``episodes`` (:func:`commit` adds them).
    ``spec``: the environment's (or import's) stream description; ``extra``: e.g. ``import``."""
    return {"format": DATASET_FORMAT, "spec": spec, "formats": list(formats), "config": config, "policy": policy,
            "command": list(sys.argv), "versions": versions, "features": sorted(features), **extra}


class EpisodeStage:
    """An episode being written into ``.mmds/staging``: fill :attr:`path`, then :meth:`finish`."""

    def __init__(self, root: Path, index: int):
        self.index = index
        self.final = staging_dir(root) / episode_name(index)
        self.path = self.final.with_name(self.final.name + ".partial")
        self.done = False

    def finish(self, record: dict) -> dict:
        """Write ``episode.json`` (``record`` plus the episode's ``bytes``), then :meth:`publish`.
        Returns the record as written."""
        record = dict(record, bytes=dir_size(self.path))
        write_json_atomic(self.path / "episode.json", record)
        self.publish()
        return record

    def publish(self) -> None:
        """Make the episode finished (its ``episode.json`` already written): everything fsynced, one
        rename to ``episode-N``, the staging folder fsynced."""
        publish_folder(self.path, self.final)
        self.done = True


@contextlib.contextmanager
def stage_episode(root: Path, index: int) -> Iterator[EpisodeStage]:
    """The one way an episode enters a dataset: ``with stage_episode(root, i) as st: write into
    st.path; st.finish(record)``. A fresh, empty ``episode-N.partial`` folder is made (a leftover of
    an interrupted run is removed); if the block raises or never calls ``finish``, the partial
    folder is removed and nothing is staged (:func:`commit` merges only finished episodes)."""
    st = EpisodeStage(Path(root), index)
    shutil.rmtree(st.path, ignore_errors=True)
    st.path.mkdir(parents=True)
    try:
        yield st
    finally:
        if not st.done:
            shutil.rmtree(st.path, ignore_errors=True)


def staged_record(root: Path, index: int) -> dict | None:
    """The record of episode ``index`` if it is already staged whole (a re-run of it only repeats work)."""
    p = staging_dir(root) / episode_name(index) / "episode.json"
    if not p.is_file() or p.parent.is_symlink():
        return None
    return parse_episode(strict_json(p, MAX_SMALL_JSON, root), str(p), index)


def read_mmds_json(root: Path) -> dict | None:
    """``meta/mmds.json`` (None when absent), checked against :class:`~mmds.datasets.meta.DatasetMeta`
    first: a damaged or mistyped file is one :class:`MmdsRuntimeError` line."""
    p = mmds_json_path(root)
    if not os.path.lexists(p):
        return None
    data = strict_json(p, MAX_MMDS_JSON, root)  # a regular file inside, capped; NaN, bad bytes, nesting: one line
    parse_meta(data, str(p))
    return data


def write_mmds_json(path: Path, meta: dict) -> None:
    """Write ``meta/mmds.json`` atomically as strictly valid JSON (a non-finite number, such as a
    noise-free sensor's ``full_well``, is written as null: no bare ``NaN`` / ``Infinity``)."""
    write_bytes_atomic(path, json_bytes(meta))


def committed_episodes(root: Path) -> list[dict]:
    meta = read_mmds_json(root)
    return list(meta.get("episodes", [])) if meta else []


def finished_staged(root: Path) -> dict[int, Path]:
    """Finished (renamed) staging episodes by index."""
    out = {}
    sd = staging_dir(root)
    if sd.is_dir():
        for p in sd.iterdir():
            if not p.is_symlink() and p.is_dir() and episode_index(p.name) is not None:
                out[episode_index(p.name)] = p
    return dict(sorted(out.items()))


def clean_interrupted(root: Path) -> list[str]:
    """Roll a pending swap forward and delete partial episodes and merge leftovers; returns what was removed."""
    roll_forward(root)
    removed = []
    sd = staging_dir(root)
    if sd.is_dir():
        for p in sd.glob("*.partial"):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
    merge = state_dir(root) / "merge.tmp"
    if merge.exists():
        shutil.rmtree(merge, ignore_errors=True)
        removed.append("merge.tmp")
    for folder in episode_file_dirs(root):
        for tmp in sorted(folder.glob("*.tmp")):
            unlink_entry(tmp)
            removed.append(str(tmp.relative_to(root)))
    return removed


def episode_file_dirs(root: Path) -> list[Path]:
    """The existing folders that hold per-episode files, ``mcap/`` and ``events/<cam>/``, each refused in one
    line when it is a symbolic link or leads outside the dataset (:func:`mmds.fsio.own_dir`): mmds deletes
    and links files in them, and a planted ``mcap -> ../elsewhere`` would have it do so elsewhere."""
    root = Path(root)
    out = [d for d in (own_dir(root, "mcap"),) if d.is_dir()]
    events = own_dir(root, "events")
    if events.is_dir():
        out += [own_dir(root, "events", p.name) for p in sorted(events.iterdir()) if p.is_symlink() or p.is_dir()]
    return out


def unlink_entry(p: Path) -> None:
    """Remove the name ``p`` (a file or a link, never what a link points to; a folder is left alone)."""
    with contextlib.suppress(FileNotFoundError):
        if not os.path.isdir(p) or os.path.islink(p):
            os.unlink(p)


def _link(root: Path, src: Path, dst: Path, *folder: str) -> None:
    """Put the staged file ``src`` at ``dst`` (in ``root/folder``, a folder of the dataset's own, never a link):
    a hard link (else a copy) under a temporary name, renamed over ``dst`` (a rename replaces a link at
    ``dst`` rather than writing through it). ``src`` must be a regular file, not a link."""
    parent = own_dir(root, *folder)
    parent.mkdir(parents=True, exist_ok=True)
    own_dir(root, *folder)  # made just now: still ours
    if not os.path.isfile(src) or os.path.islink(src):
        raise MmdsRuntimeError(f"{src} is not a regular file: the staged episode is damaged or planted (delete its "
                               "folder)")
    tmp = dst.with_name(dst.name + ".tmp")
    unlink_entry(tmp)
    try:
        os.link(src, tmp, follow_symlinks=False)
    except OSError:
        shutil.copyfile(src, tmp, follow_symlinks=False)
    os.replace(tmp, dst)


def commit(root: Path, meta: dict, has_lerobot: bool, upto: int | None = None) -> list[int]:
    """Merge the finished staging episodes that extend the committed prefix; returns their indices.

    ``meta`` is the mmds.json content without ``episodes``; the episode list is extended here.
    Episodes after a gap stay staged (a later resume fills the gap).
    """
    root = Path(root)
    clean_interrupted(root)
    episodes = committed_episodes(root)
    staged = finished_staged(root)
    nxt, new = len(episodes), []
    while nxt in staged and (upto is None or nxt < upto):
        new.append(nxt)
        nxt += 1
    if not new:
        return []
    infos = [parse_episode(strict_json(staged[i] / "episode.json", MAX_SMALL_JSON, root),
                           str(staged[i] / "episode.json"), i) for i in new]  # typed, bounded, index i
    for i, info in zip(new, infos, strict=True):
        for cam in info.get("event_cameras", []):
            dst = sidecar_path(root, cam, i)  # cam checked there: a plain name
            _link(root, staged[i] / "events" / f"{cam}.parquet", dst, "events", cam)
        if info.get("mcap"):
            _link(root, staged[i] / f"{episode_name(i)}.mcap", mcap_path(root, i), "mcap")
    full_meta = dict(meta, episodes=episodes + infos)
    if has_lerobot:
        merge = state_dir(root) / "merge.tmp"
        fast_merge.merge_episodes(root if episodes else None, [staged[i] / "lerobot" for i in new], merge)
        write_mmds_json(merge / "meta" / "mmds.json", full_meta)
        fsync_tree(merge)
        write_json_atomic(state_dir(root) / "swap.json", {"new": str(merge.resolve())})
        roll_forward(root)
    else:
        write_mmds_json(mmds_json_path(root), full_meta)
    for i in new:
        shutil.rmtree(staged[i], ignore_errors=True)
    return new


def _journal_target(root: Path, journal: Path) -> Path:
    """The merge folder ``journal`` may act on: only ever this dataset's own ``.mmds/merge.tmp``.

    A journal naming that folder (absolute, or relative to the working folder as older versions
    wrote it) is followed; one naming a ``.mmds/merge.tmp`` that no longer exists is that of a
    dataset moved mid-commit (ours is used). Anything else (another folder, a symlink out of the
    state folder, damaged JSON) raises before anything is moved or deleted."""
    merge, old = state_dir(root) / "merge.tmp", state_dir(root) / "old"

    def refuse(why: str) -> MmdsRuntimeError:
        return MmdsRuntimeError(f"{journal} {why}: a commit journal only ever names this dataset's {merge}; "
                                f"delete {journal} (it was planted or damaged) and run the command again")

    try:
        data = json.loads(read_capped(journal, MAX_SMALL_JSON))  # a regular file, capped
    except (MmdsError, ValueError, RecursionError):
        raise refuse("is not readable JSON") from None
    new = data.get("new") if isinstance(data, dict) else None
    if not isinstance(new, str) or not new or "\0" in new:
        raise refuse("names no merge folder")
    shown = repr(new) if len(repr(new)) <= 120 else repr(new)[:119] + "…"
    for p in (merge, old):
        if p.is_symlink():
            raise refuse(f"would act on {p}, a symlink (to {os.path.realpath(p)})")
    if os.path.realpath(new) == os.path.realpath(merge):
        return merge
    if Path(new).parts[-2:] == (".mmds", "merge.tmp") and not os.path.lexists(new):
        return merge  # the dataset was moved during a commit: its merge folder moved with it
    raise refuse(f"names {shown}, not this dataset's merge folder")


def roll_forward(root: Path) -> None:
    """Finish an interrupted swap of a merged dataset into ``root`` (idempotent)."""
    root = Path(root)
    journal = state_dir(root) / "swap.json"
    if not journal.is_file():
        return
    new = _journal_target(root, journal)
    old = state_dir(root) / "old"
    old.mkdir(parents=True, exist_ok=True)
    if (new / "meta").exists():
        # the new dataset is not fully in place: first take the old meta out (readers see no dataset),
        # then swap the data folders, and put the new meta in last
        if (root / "meta").exists():
            shutil.rmtree(old / "meta", ignore_errors=True)
            os.replace(root / "meta", old / "meta")
        for name in LEROBOT_DIRS:
            if (new / name).exists():
                if (root / name).exists():
                    shutil.rmtree(old / name, ignore_errors=True)
                    os.replace(root / name, old / name)
                os.replace(new / name, root / name)
        os.replace(new / "meta", root / "meta")
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(new, ignore_errors=True)
    journal.unlink()
