"""``mmds eval``: train SAC or PPO on an encoder's features online, evaluate on several conditions.

``RUN/`` (``--out``) gets ``config.json`` (resolved options, versions, command line), one folder per
seed ``seed_<s>/`` with ``metrics.jsonl`` + ``metrics.csv`` (evaluation rows: frame, condition,
return mean / std over the deterministic episodes), ``train.jsonl`` (one row per training episode
or PPO update), ``curves.png``, ``checkpoint.pt`` (+ ``replay/`` chunks; resumed with
``--resume``), and at the end ``policy/`` (loadable by ``mmds collect --policy``),
``critic.safetensors`` and ``summary.json``; then ``RUN/summary.json`` and ``RUN/curves.png``
over all seeds.

Frames are environment frames (agent steps x action repeat, the pixel-RL convention). Evaluation
runs at frame 0, every ``eval_every`` frames and at the end: ``eval_episodes`` deterministic
episodes on each evaluation condition, with the same episode seeds every time.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from mmds import perf, protocols
from mmds.config import from_dict, read_saved
from mmds.errors import MmdsError
from mmds.finetune.config import EvalConfig, agent_config, check, protocol_deviations, resolved
from mmds.finetune.observe import resolve
from mmds.finetune.records import plot_curves, summarise

#: Memory one ``--parallel`` seed process needs (spawned: its own torch, renderer, replay of 100k
#: 84x84 frames); --parallel is lowered to what the free memory holds at this much each.
SEED_WORKER_BYTES = 2 * 2**30


def evaluate(cfg: EvalConfig, progress=None) -> dict:
    """All seeds of one configuration; returns RUN/summary.json's content."""
    cfg, seeds = prepare_run(cfg)
    t0 = time.perf_counter()
    notes = []
    workers = min(cfg.parallel, len(seeds))
    if workers > 1:
        workers, note = perf.worker_cap(workers, SEED_WORKER_BYTES, "--parallel")
        notes = [note] if note else []
    if workers > 1:
        results = _parallel(cfg, seeds, progress, workers)
    else:
        results = [run_seed(cfg, s, Path(cfg.out) / f"seed_{s}", progress) for s in seeds]
    return finish_run(cfg, results, time.perf_counter() - t0) | {"notes": notes}


def prepare_run(cfg: EvalConfig) -> tuple[EvalConfig, list[int]]:
    """Check ``cfg``, claim its run folder (``config.json``) and return the resolved config and its seeds.
    Every mistake visible before training is raised here, before anything is written."""
    from mmds.fsio import write_json_atomic
    from mmds.versions import versions

    devs = protocol_deviations(resolved(cfg))  # the options given that differ from the --protocol
    cfg = resolved(cfg)
    check(cfg)
    resolve(cfg.encoder, cfg.modalities, cfg.cameras, cfg.size, cfg.frame_stack, 1.0, cfg.seed,  # its errors first
            fusion=cfg.fusion, encoder_options=cfg.encoder_options)
    from mmds.perf import tune_malloc

    tune_malloc()
    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise MmdsError(f"output folder {out} is not empty: add --resume to continue it, or choose a new --out")
    if cfg.resume and (out / "config.json").is_file():
        old = read_saved(EvalConfig, out / "config.json").to_dict()
        fixed = [k for k in ("encoder", "mode", "algo", "protocol", "env", "modalities", "condition", "seed", "size",
                             "aux", "event_t0")
                 if old.get(k) != cfg.to_dict()[k]]
        if fixed:
            raise MmdsError(f"--resume: {out} was run with a different --{fixed[0].replace('_', '-')} "
                            f"({old.get(fixed[0])!r})")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", {"config": cfg.to_dict(), "agent": dataclasses.asdict(agent_config(cfg)),
                                            "protocol": protocols.summary(cfg.protocol, devs),
                                            "versions": versions(), "command": sys.argv})
    return cfg, list(range(cfg.seed, cfg.seed + cfg.seeds))


def finish_run(cfg: EvalConfig, results: list[dict], seconds: float) -> dict:
    """RUN/summary.json and RUN/curves.png over the seeds' results; returns the summary."""
    from mmds.fsio import write_json_atomic

    summary = summarise(cfg, results, seconds)
    write_json_atomic(Path(cfg.out) / "summary.json", summary | {"run": "."})  # records name their own folder "."
    plot_curves([Path(cfg.out)], Path(cfg.out) / "curves.png")
    return summary


def _seed_worker(cfg_dict: dict, seed: int, folder: str, queue) -> dict:
    import os

    import torch

    from mmds.perf import tune_malloc

    tune_malloc()
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, cfg_dict["parallel"])))  # no oversubscription
    cfg = from_dict(EvalConfig, cfg_dict, check=False)
    return run_seed(cfg, seed, Path(folder), progress=queue.put)


def _parallel(cfg: EvalConfig, seeds: list[int], progress, workers: int) -> list[dict]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # no GL context or torch threads inherited
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            given = dataclasses.replace(cfg, parallel=workers).to_dict()  # the threads each worker may use
            futs = [pool.submit(_seed_worker, given, s, str(Path(cfg.out) / f"seed_{s}"), queue) for s in seeds]
            while not all(f.done() for f in futs):
                try:
                    n = queue.get(timeout=0.2)
                    if progress:
                        progress(n)
                except Exception:  # noqa: BLE001 - queue.Empty through the manager proxy
                    pass
            return [f.result() for f in futs]


def run_seed(cfg: EvalConfig, seed: int, folder: Path, progress=None) -> dict:
    """Train and evaluate one seed in ``folder`` (resuming from its checkpoint with ``cfg.resume``)."""
    cfg = resolved(cfg)  # idempotent: a worker process may get the config as given
    if (folder / "summary.json").is_file() and cfg.resume:
        done = json.loads((folder / "summary.json").read_text())
        if done["frames"] >= cfg.frames:
            return done  # finished; a larger --frames continues it from its last checkpoint
        (folder / "summary.json").unlink()
    from mmds.finetune.seed_run import SeedRun

    if cfg.algo == "sac":
        from mmds.finetune.sac_loop import sac_loop

        return sac_loop(SeedRun(cfg, seed, folder, progress))
    from mmds.finetune.ppo_loop import ppo_loop

    return ppo_loop(SeedRun(cfg, seed, folder, progress))
