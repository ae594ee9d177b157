"""The trainer shared by every pretraining method: data, optimiser, checkpoints, logs, export.

``DIR`` (``--out``) receives ``config.json`` (resolved options, versions, command line),
``metrics.jsonl`` (one line per logged step; the same scalars in ``tensorboard/``),
``checkpoint.pt`` (model, optimiser, step, every RNG and the loader's position; written to a
temporary file and renamed, so the last good one always survives kill -9 or a NaN), ``loss.png``
and ``encoder/`` (the exported encoder) at the end, and ``summary.json`` (with the exported
encoder's feature spread on held-out episodes relative to its initialisation,
:mod:`mmds.pretrain.spread`, and ``warnings``). A method is a module
with ``batch_kind``, ``trainable()``, ``loss(batch, generator) -> (loss, metrics)``, optional
``after_step()`` / ``after_batch()`` and ``export_encoder()``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mmds.checkpoint import load_checkpoint
from mmds.checkpoint import save_checkpoint as write_checkpoint
from mmds.device import resolve_device
from mmds.errors import MmdsError, MmdsRuntimeError, choose
from mmds.versions import versions

METHODS = ("a2c", "dmr", "ddm", "curl", "ae", "deepmdp", "random")


@dataclass
class PretrainConfig:
    method: str = "a2c"
    data: str = ""
    encoder: str = "auto"  # auto: the method's paper encoder (mmds.pretrain.build)
    steps: int = 1000
    batch_size: int | None = None  # method default
    lr: float | None = None  # method default
    frame_stack: int = 3
    streams: tuple[str, ...] | None = None
    out: str = "runs/pretrain"
    resume: bool = False
    seed: int = 0
    device: str = "auto"
    checkpoint_every: int = 100
    log_every: int = 10
    no_attention: bool = False
    precision: str = "auto"  # auto (bf16 autocast on CUDA, fp32 on CPU), bf16 or fp32
    compile: bool = False  # torch.compile the method's loss (forward + backward graphs)
    compile_backend: str = "inductor"  # any torch.compile backend (aot_eager: no C compiler needed)
    tensorboard: bool = True  # also log metrics to DIR/tensorboard
    options: dict = field(default_factory=dict)  # method-specific (e.g. queue_size, momentum)
    holdout: float = 0.1  # fraction of episodes held out of training (the feature-spread check)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def pretrain(cfg: PretrainConfig, progress=None) -> dict:
    """Train ``cfg.method`` on the dataset ``cfg.data``; returns the summary (also in summary.json).
    Under ``torchrun`` every process trains a data-parallel replica (:mod:`mmds.pretrain.distributed`)."""
    if cfg.method not in METHODS:
        raise choose("method", cfg.method, METHODS)
    if cfg.steps < 0:
        raise MmdsError("--steps must be at least 0")
    if cfg.precision not in ("auto", "bf16", "fp32"):
        raise MmdsError(f"unknown --precision {cfg.precision!r}: choose auto, bf16 or fp32")
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise MmdsError(f"output folder {out} is not empty: add --resume to continue it, or choose a new --out")
    if cfg.resume and not ckpt_path.is_file() and out.exists() and any(out.iterdir()):
        raise MmdsError(f"--resume: {out} holds no checkpoint.pt")
    if not cfg.data or not Path(cfg.data).is_dir():
        raise MmdsError(f"--data {cfg.data!r}: no such dataset folder")
    from mmds.perf import tune_malloc
    from mmds.pretrain.distributed import init_distributed

    tune_malloc()

    device = resolve_device(cfg.device)
    dist = init_distributed(device)
    device = dist.device(device)
    try:
        summary = _pretrain(cfg, progress, dist, device, out, ckpt_path)
        dist.barrier()  # ranks leave together: a rank whose gloo threads are still live at exit can abort
        return summary
    finally:
        dist.close()  # no barrier after an exception: a rank that failed alone would wait for the others


def _pretrain(cfg: PretrainConfig, progress, dist, device, out: Path, ckpt_path: Path) -> dict:
    from mmds.datasets.cache import load_cache
    from mmds.datasets.layout import write_json_atomic
    from mmds.datasets.loader import BatchLoader, LoaderConfig
    from mmds.finetune.observe import GOT_DEPTH_CLIP
    from mmds.pretrain.build import build_method, resolve_encoder
    from mmds.pretrain.spread import holdout_episodes

    arch = resolve_encoder(cfg.method, cfg.encoder, cfg.no_attention)
    if not 0 <= cfg.holdout < 1:
        raise MmdsError(f"--holdout must be in [0, 1), got {cfg.holdout}")
    if dist.main:
        load_cache(cfg.data)  # rank 0 builds the cache; the others wait, then open it
    dist.barrier()
    cache = load_cache(cfg.data)
    if not cache.image_keys:
        raise MmdsError(f"{cfg.data} has no image streams to pretrain on")
    # the same normalised inputs the exported encoder will see; method augmentations come on top
    got = arch == "got"  # GoT reads the goal; its depth is clipped at 5 m (Depth Matters §3.5)
    lcfg = LoaderConfig(streams=cfg.streams, frame_stack=cfg.frame_stack, kind="obs", pad=0,
                        seed=cfg.seed + 1000 * dist.rank, device=str(device), goal=got,
                        depth_clip=GOT_DEPTH_CLIP if got else None)
    n_ep = len(cache.episode_bounds)
    held = holdout_episodes(n_ep, cfg.holdout)
    loader = BatchLoader(cache, lcfg, episodes=[e for e in range(n_ep) if e not in held])
    streams = {k: loader.channels(k) for k in loader.streams}
    rgb = [k for k in loader.streams if k not in loader.depth and k not in loader.event_keys]
    action_dim = int(np.prod(cache.arrays["action"].shape[1:])) if "action" in cache.arrays else 0
    n_frames = int(sum(hi - lo for lo, hi in loader.bounds))
    method, mcfg = build_method(cfg, streams, rgb, loader.image_size, action_dim, device, n_frames=n_frames)
    warnings = list(getattr(method, "notes", []))
    loader.cfg.mask_ratio = float(getattr(mcfg, "mask_ratio", 0.0) or 0.0)
    if loader.cfg.mask_ratio and _recorded_occluded(cfg.data):
        warnings.append(f"{cfg.method}: the dataset was recorded under occlusion; the loader's mask_ratio "
                        f"{loader.cfg.mask_ratio} masks it again (--option mask_ratio=0 turns that off)")
    batch_size = getattr(mcfg, "batch_size", 256) if mcfg else 256
    if batch_size % dist.world:
        raise MmdsError(f"--batch-size {batch_size} does not split over {dist.world} processes")
    loader.cfg.batch_size = batch_size // dist.world  # per process; the global batch is batch_size
    dist.broadcast_parameters(method)
    loader.set_kind(getattr(method, "batch_kind", "obs"))
    updates_per_batch = getattr(mcfg, "updates_per_batch", 1) if mcfg else 1
    params = method.trainable() if hasattr(method, "trainable") else []
    opt = torch.optim.Adam(params, lr=mcfg.lr) if params else None
    gen = torch.Generator().manual_seed(cfg.seed + 1 + 1000 * dist.rank)
    step = 0
    dist.barrier()  # every rank has checked the output folder before rank 0 writes into it
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and device.type == "cuda")
    resolved = {"config": cfg.to_dict(), "encoder": arch, "held_out_episodes": held,
                "method_config": dataclasses.asdict(mcfg) if mcfg else {},
                "loader": dataclasses.asdict(loader.cfg), "streams": streams, "image_size": list(loader.image_size),
                "dataset_fingerprint": cache.meta["fingerprint"], "versions": versions(), "command": sys.argv,
                "world_size": dist.world, "precision": "bf16" if bf16 else "fp32", "action_dim": action_dim}
    if cfg.resume and ckpt_path.is_file():
        ck = load_checkpoint(ckpt_path, device)
        _check_resume(ck, cfg, out, cache.meta["fingerprint"])
        method.load_state_dict(ck["model"])
        if opt is not None:
            opt.load_state_dict(ck["optimizer"])
        ranks = ck.get("ranks", [{"generator": ck["generator"], "loader_rng": ck["loader_rng"]}])
        if len(ranks) != dist.world:
            raise MmdsError(f"--resume: the checkpoint was written by {len(ranks)} process(es); resume with "
                            f"{len(ranks)}, not {dist.world}")
        gen.set_state(ranks[dist.rank]["generator"])
        torch.set_rng_state(ck["torch_rng"])
        loader.rng.bit_generator.state = ranks[dist.rank]["loader_rng"]
        step = int(ck["step"])
    if dist.main:
        write_json_atomic(out / "config.json", resolved)
    data_position = loader.rng.bit_generator.state  # of the next batch to train on

    def save_checkpoint():
        ranks = dist.gather_objects({"generator": gen.get_state(), "loader_rng": data_position})
        if not dist.main:
            return
        write_checkpoint({"model": method.state_dict(), "optimizer": opt.state_dict() if opt else None,
                          "step": step, "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
                          "loader_rng": data_position, "ranks": ranks, "config": cfg.to_dict(),
                          "dataset_fingerprint": cache.meta["fingerprint"]}, ckpt_path)

    loss_fn = getattr(method, "loss", None)  # the random baseline has none
    if cfg.compile and loss_fn is not None:  # graph breaks (e.g. on the generator) run those parts eagerly
        loss_fn = torch.compile(method.loss, backend=cfg.compile_backend)
    t0, compute = time.perf_counter(), 0.0
    board = _tensorboard(out) if dist.main and cfg.tensorboard else None
    batches = iter(loader) if opt is not None and step < cfg.steps else None  # prefetching thread
    metrics_file = open(out / "metrics.jsonl", "a") if dist.main else None  # noqa: SIM115 - closed below
    try:
        while opt is not None and step < cfg.steps:
            batch = next(batches)
            data_position = batch.pop("rng_state")
            for _ in range(updates_per_batch):
                if step >= cfg.steps:
                    break
                tc = time.perf_counter()
                with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
                    loss, m = loss_fn(batch, gen)  # weights and optimiser state stay fp32
                if not dist.all_finite(loss.item()):
                    raise MmdsRuntimeError(f"loss became {loss.item()} at step {step}: training stopped, the last good "
                                    f"checkpoint is {ckpt_path if ckpt_path.exists() else 'not written yet'}; "
                                    "lower --lr or check the data")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                dist.average_gradients(params)
                opt.step()
                if hasattr(method, "after_step"):
                    method.after_step()
                compute += time.perf_counter() - tc
                step += 1
                if metrics_file and (step % cfg.log_every == 0 or step == cfg.steps):
                    metrics_file.write(json.dumps({"step": step, "time": round(time.perf_counter() - t0, 3), **m})
                                       + "\n")
                    metrics_file.flush()
                    if board:
                        for k, v in m.items():
                            board.add_scalar(f"{cfg.method}/{k}", v, step)
                if progress and dist.main:
                    progress(1)
            if dist.active and getattr(method, "_last_keys", None) is not None:
                method._last_keys = dist.gather_cat(method._last_keys)  # every rank's keys into the queue
                method._last_index = dist.gather_cat(method._last_index)  # and the frames they are of
            if hasattr(method, "after_batch"):
                method.after_batch()
            if step % cfg.checkpoint_every < updates_per_batch or step >= cfg.steps:
                save_checkpoint()
    finally:
        if metrics_file:
            metrics_file.close()
        if board:
            board.close()
    if opt is None:
        save_checkpoint()
    in_sync = dist.in_sync(method)
    if not dist.main:
        return {"rank": dist.rank, "steps": step, "replicas_in_sync": in_sync}
    from mmds import encoders

    enc = method.export_encoder()
    encoders.export(enc, out / "encoder", method=cfg.method, frame_stack=cfg.frame_stack,
                    normalisation=_normalisation(loader), dataset=str(Path(cfg.data).resolve()),
                    dataset_fingerprint=cache.meta["fingerprint"], steps=step)
    _plot_losses(out)
    spread = _spread(cfg, cache, loader, held, enc, streams, rgb, action_dim, device)
    if spread["collapsed"]:
        warnings.append(f"feature spread {spread['relative']:.3g}x the fresh encoder's on {spread['on']}: the "
                        "encoder's features barely change from frame to frame (collapsed); do not trust results "
                        "built on it")
    elif spread["offset_dominated"]:
        warnings.append(f"the direction of the features spreads {spread['relative_direction']:.3g}x the fresh "
                        f"encoder's on {spread['on']}: a constant offset dominates them (a Linear -> LayerNorm "
                        "downstream, as SAC's trunk, has to learn to remove it)")
    wall = time.perf_counter() - t0
    summary = {"method": cfg.method, "encoder": arch, "steps": step, "seconds": round(wall, 2),
               "out": str(out.resolve()), "encoder_path": str((out / "encoder").resolve()),
               "final": _last_metrics(out), "compute_seconds": round(compute, 2),
               "data_wait_seconds": round(loader.wait_seconds, 3),  # after the first (warm-up) batch
               "data_wait_fraction": round(loader.wait_seconds / max(compute, 1e-9), 4) if step else 0.0,
               "batches_waited_for": round(loader.wait_fraction, 3), "world_size": dist.world,
               "replicas_in_sync": in_sync, "feature_spread": spread, "warnings": warnings}
    write_json_atomic(out / "summary.json", summary)
    return summary


#: options that shape what a run trains on or starts from: a resumed run must keep them
RESUME_FIXED = ("method", "encoder", "seed", "holdout", "options", "lr", "batch_size", "frame_stack", "streams",
                "no_attention", "precision")


def _check_resume(ck: dict, cfg: PretrainConfig, out: Path, fingerprint: str) -> None:
    """Refuse a --resume whose options would not continue the same run (same batches, the same
    held-out episodes and the same initialisation the feature-spread check compares against)."""
    old, new = ck["config"], cfg.to_dict()
    for k in RESUME_FIXED:
        if k in old and old[k] != new[k]:
            raise MmdsError(f"--resume: {out} was trained with --{k.replace('_', '-')} {old[k]!r}, not {new[k]!r}: "
                            "resume with the same options, or start a new --out")
    if ck.get("dataset_fingerprint", fingerprint) != fingerprint:
        raise MmdsError(f"--resume: {out} was trained on a different version of {cfg.data} (its fingerprint "
                        "changed): start a new --out")


def _recorded_occluded(data: str) -> bool:
    """Whether the dataset was recorded under an ``occlusion`` condition (mmds' own metadata)."""
    from mmds.datasets.layout import read_mmds_json

    c = ((read_mmds_json(Path(data)) or {}).get("config") or {})
    return bool(c.get("occlusion")) or "occlusion" in str(c.get("condition") or "").split("+")


def _spread(cfg, cache, loader, held, enc, streams, rgb, action_dim, device) -> dict:
    """The exported encoder's feature spread on held-out frames vs a fresh build (same seed)."""
    from mmds.datasets.loader import BatchLoader
    from mmds.pretrain import spread
    from mmds.pretrain.build import build_method

    view = BatchLoader(cache, dataclasses.replace(loader.cfg, pad=0, hflip=0.0, vflip=0.0, color_jitter=0.0,
                                                  mask_ratio=0.0, kind="obs", device="cpu"),
                       episodes=held or None)  # none held out: every (training) episode
    obs = view.frames(spread.evenly(view.valid))
    fresh = build_method(cfg, streams, rgb, loader.image_size, action_dim, device)[0].export_encoder()
    return spread.report(enc, fresh, obs, held)


def _tensorboard(out: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir=str(out / "tensorboard"), flush_secs=30)


def _normalisation(loader) -> dict:
    def one(k):
        if k in loader.depth:
            return {"kind": "depth", **loader.depth[k]}
        if k in loader.event_keys:
            return {"kind": "events", "representation": "voxel", "bins": loader.cfg.event_bins,
                    "normalisation": "e2vid"}
        return {"kind": "rgb", "scale": 1 / 255}

    return {k: one(k) for k in loader.streams}


def _last_metrics(out: Path) -> dict:
    p = out / "metrics.jsonl"
    lines = p.read_text().splitlines() if p.is_file() else []
    return json.loads(lines[-1]) if lines else {}


def _plot_losses(out: Path) -> None:
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()] \
        if (out / "metrics.jsonl").is_file() else []
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in rows[-1] if k not in ("step", "time")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3), squeeze=False)
    steps = np.array([r["step"] for r in rows])
    for ax, k in zip(axes[0], keys, strict=True):
        ax.plot(steps, [r.get(k, np.nan) for r in rows])
        ax.set_xlabel("step")
        ax.set_title(k)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=100)
    plt.close(fig)
