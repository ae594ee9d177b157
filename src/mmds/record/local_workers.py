"""``mmds collect``'s local workers: W processes on this machine, each with one environment (one
renderer), pulling episode indices from a queue and staging finished episodes; the parent reports
progress and commits (see :mod:`mmds.record.driver`). ``--backend ray``: :mod:`mmds.record.ray_actors`."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import sys
from pathlib import Path

from mmds.config import from_dict
from mmds.datasets.mcap_writer import warm_up
from mmds.envs import renderer
from mmds.errors import MmdsRuntimeError, is_disk_full
from mmds.record.config import CollectConfig
from mmds.record.recorder import EpisodeRecorder


def _worker(cfg_dict: dict, root: str, tasks, results, slot: int = 0, n_workers: int = 1) -> None:
    """Worker process: pull episode indices, record them, report frames and finished episodes."""
    _pin_to_core(slot, n_workers)
    try:
        rec = EpisodeRecorder(from_dict(CollectConfig, cfg_dict, check=False), Path(root))
        while True:
            try:
                index = tasks.get_nowait()
            except queue.Empty:
                break
            record = rec.record(index, progress=lambda n: results.put(("frames", n)))
            results.put(("episode", record))
    except Exception as exc:  # reported to the parent, which raises it
        msg = os_error_message(exc, root) if isinstance(exc, OSError) or is_disk_full(exc) else \
            f"{type(exc).__name__}: {exc}"
        results.put(("error", msg))
    results.put(("exit", None))


def _pin_to_core(slot: int, n_workers: int) -> None:
    """Pin worker ``slot`` to its own core when there are enough cores (a worker is single-threaded:
    renderer, encoders and writers run in its main thread), so workers do not migrate and share."""
    if not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    if 1 < n_workers <= len(cpus):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpus[slot]})


def os_error_message(exc: BaseException, root) -> str:
    if is_disk_full(exc):
        return f"disk full while writing to {root}: free some space, then run again with --resume"
    return f"cannot write to {root}: {getattr(exc, 'strerror', None) or exc}"


def warm_imports(cfg) -> None:
    """Import the writers' libraries (and compile rosbags' serialisers) once, before forking."""
    if "lerobot" in cfg.format:
        import lerobot.datasets.lerobot_dataset  # noqa: F401
    if "mcap" in cfg.format:
        warm_up()


def run_parallel(cfg, root: Path, todo: list[int], progress, on_episode) -> None:
    # fork: workers inherit the imported libraries (lerobot + torch take seconds to import). Only
    # safe while this process has no OpenGL context (environments render lazily; the CLI's parent
    # never renders); otherwise spawn fresh interpreters.
    fork_ok = sys.platform.startswith("linux") and not renderer.gl_context_opened
    ctx = mp.get_context("fork" if fork_ok else "spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for i in todo:
        tasks.put(i)
    n_workers = min(cfg.workers, len(todo))
    procs = [ctx.Process(target=_worker, args=(cfg.to_dict(), str(root), tasks, results, k, n_workers), daemon=True)
             for k in range(n_workers)]
    for p in procs:
        p.start()
    alive, error = n_workers, None
    try:
        while alive:
            try:
                kind, payload = results.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    raise MmdsRuntimeError("collection workers died unexpectedly: run again with --resume") from None
                continue
            if kind == "frames" and progress:
                progress(payload)
            elif kind == "episode":
                on_episode(payload)
            elif kind == "error":
                error = error or payload
                for p in procs:
                    p.terminate()
            elif kind == "exit":
                alive -= 1
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
    if error:
        raise MmdsRuntimeError(error if error.startswith(("disk full", "cannot write")) else
                               f"collection failed: {error}")
