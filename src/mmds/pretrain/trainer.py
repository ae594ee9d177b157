"""The trainer shared by every pretraining method: data, optimiser, checkpoints, logs, export.

``DIR`` (``--out``) receives ``config.json`` (resolved options, versions, command line),
``metrics.jsonl`` (one line per logged step; the same scalars in ``tensorboard/``),
``checkpoint.pt`` (model, optimiser, step, every RNG and the loader's position; written to a
temporary file and renamed, so the last good one always survives kill -9 or a NaN), ``loss.png``
and ``encoder/`` (the exported encoder) at the end, and ``summary.json`` (with the exported
encoder's feature spread on held-out episodes relative to its initialisation,
:mod:`mmds.pretrain.spread`, and ``warnings``). A method is a
:class:`~mmds.pretrain.registry.PretrainMethod` registered in :mod:`mmds.pretrain.registry`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mmds import encoders, protocols
from mmds.checkpoint import load_checkpoint
from mmds.checkpoint import save_checkpoint as write_checkpoint
from mmds.datasets.cache import DecodedCache, load_cache
from mmds.datasets.loader import BatchLoader, LoaderConfig
from mmds.device import resolve_device
from mmds.encoders.got import GOT_DEPTH_CLIP
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.fsio import write_json_atomic
from mmds.perf import tune_malloc
from mmds.pretrain import outputs, registry, spread
from mmds.pretrain.build import build_method, resolve_encoder
from mmds.pretrain.config import PretrainConfig, protocol_deviations, resolved
from mmds.pretrain.distributed import Dist, init_distributed
from mmds.pretrain.outputs import MetricsLog
from mmds.pretrain.registry import PretrainMethod
from mmds.versions import versions


def __getattr__(name: str) -> tuple[str, ...]:
    """``METHODS``: every registered method's name, in order (:func:`mmds.pretrain.registry.names`)."""
    if name == "METHODS":
        return registry.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class _Run:
    """One run's fixed parts: its options, process group, device and output folder."""

    cfg: PretrainConfig
    dist: Dist
    device: torch.device
    out: Path

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.pt"

    @property
    def bf16(self) -> bool:
        """Losses under bf16 autocast (weights and optimiser state stay fp32)."""
        return self.cfg.precision == "bf16" or (self.cfg.precision == "auto" and self.device.type == "cuda")


@dataclass
class _Data:
    """The run's data: the decoded cache, the loader over the training episodes, the held-out ones."""

    cache: DecodedCache
    loader: BatchLoader
    held: list[int]
    streams: dict[str, int]  # feature -> input channels (stacked)
    rgb: list[str]
    action_dim: int

    @property
    def fingerprint(self) -> str:
        return self.cache.meta["fingerprint"]


@dataclass
class _State:
    """What the training loop advances and a checkpoint keeps."""

    method: PretrainMethod
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer | None  # None: nothing to train (random)
    gen: torch.Generator  # the method's augmentations
    step: int = 0
    data_position: dict | None = None  # the loader's sampler state before the next batch to train on


def pretrain(cfg: PretrainConfig, progress: Callable[[int], None] | None = None) -> dict:
    """Train ``cfg.method`` on the dataset ``cfg.data``; returns the summary (also in summary.json).
    Under ``torchrun`` every process trains a data-parallel replica (:mod:`mmds.pretrain.distributed`)."""
    cfg.check()
    devs = protocol_deviations(cfg)  # the options given that differ from the --protocol
    cfg = resolved(cfg)
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise MmdsError(f"output folder {out} is not empty: add --resume to continue it, or choose a new --out")
    if cfg.resume and not ckpt_path.is_file() and out.exists() and any(out.iterdir()):
        raise MmdsError(f"--resume: {out} holds no checkpoint.pt")
    if not cfg.data or not Path(cfg.data).is_dir():
        raise MmdsError(f"--data {cfg.data!r}: no such dataset folder")
    tune_malloc()

    device = resolve_device(cfg.device)
    dist = init_distributed(device)
    device = dist.device(device)
    try:
        summary = _pretrain(_Run(cfg, dist, device, out), progress, protocols.summary(cfg.protocol, devs))
        dist.barrier()  # ranks leave together: a rank whose gloo threads are still live at exit can abort
        return summary
    finally:
        dist.close()  # no barrier after an exception: a rank that failed alone would wait for the others


def _pretrain(run: _Run, progress: Callable[[int], None] | None, protocol: dict | None) -> dict:
    cfg, dist = run.cfg, run.dist
    arch = resolve_encoder(cfg.method, cfg.encoder, cfg.no_attention)
    data = _load_data(run, arch)
    st, mcfg, warnings = _setup(run, data)
    dist.barrier()  # every rank has checked the output folder before rank 0 writes into it
    if dist.main:
        run.out.mkdir(parents=True, exist_ok=True)
    resolved = _resolved(run, arch, data, mcfg) | {"protocol": protocol}
    if cfg.resume and run.ckpt_path.is_file():
        _resume(run, data, st)
    if dist.main:
        write_json_atomic(run.out / "config.json", resolved)
    st.data_position = data.loader.rng.bit_generator.state  # of the next batch to train on
    t0 = time.perf_counter()
    compute = _train(run, data, st, progress, t0)
    if st.opt is None:
        _save_checkpoint(run, data, st)
    in_sync = dist.in_sync(st.method)
    if not dist.main:
        return {"rank": dist.rank, "steps": st.step, "replicas_in_sync": in_sync}
    return _finish(run, data, st, arch, warnings, compute, t0, in_sync, protocol)


def _load_data(run: _Run, arch: str) -> _Data:
    """The cache (built by rank 0) and a loader over the training episodes."""
    cfg, dist = run.cfg, run.dist
    if dist.main:
        load_cache(cfg.data)  # rank 0 builds the cache; the others wait, then open it
    dist.barrier()
    cache = load_cache(cfg.data)
    if not cache.image_keys:
        raise MmdsError(f"{cfg.data} has no image streams to pretrain on")
    # the same normalised inputs the exported encoder will see; method augmentations come on top
    got = arch == "got"  # GoT reads the goal; its depth is clipped at 5 m (Depth Matters §3.5)
    streams = cfg.streams or _streams_of_kinds(cache, cfg.modalities)
    lcfg = LoaderConfig(streams=streams, frame_stack=cfg.frame_stack, kind="obs", pad=0,
                        seed=cfg.seed + 1000 * dist.rank, device=str(run.device), goal=got,
                        depth_clip=GOT_DEPTH_CLIP if got else None, event_t0=cfg.event_t0)
    n_ep = len(cache.episode_bounds)
    held = spread.holdout_episodes(n_ep, cfg.holdout)
    loader = BatchLoader(cache, lcfg, episodes=[e for e in range(n_ep) if e not in held])
    streams = {k: loader.channels(k) for k in loader.streams}
    rgb = [k for k in loader.streams if k not in loader.depth and k not in loader.event_keys]
    action_dim = int(np.prod(cache.arrays["action"].shape[1:])) if "action" in cache.arrays else 0
    return _Data(cache, loader, held, streams, rgb, action_dim)


def _streams_of_kinds(cache, kinds: tuple[str, ...]) -> tuple[str, ...] | None:
    """The cache's image streams of the given kinds (rgb, depth, events); None (all) without kinds."""
    if not kinds:
        return None

    def kind(k: str) -> str:
        return "depth" if k.endswith("_depth") else "events" if k.startswith("observation.events.") else "rgb"

    every = list(dict.fromkeys([*cache.image_keys, *cache.event_keys]))
    keys = tuple(k for k in every if kind(k) in kinds)
    if not keys:
        raise MmdsError(f"the dataset has no {'/'.join(kinds)} streams (it has {', '.join(every)})")
    return keys


def _setup(run: _Run, data: _Data) -> tuple[_State, Any, list[str]]:
    """The method (same initial weights on every rank), its batches, optimiser and generator;
    also its config and the warnings so far."""
    cfg, dist, loader = run.cfg, run.dist, data.loader
    n_frames = int(sum(hi - lo for lo, hi in loader.bounds))
    method, mcfg = build_method(cfg, data.streams, data.rgb, loader.image_size, data.action_dim, run.device,
                                n_frames=n_frames)
    warnings = list(method.notes)
    loader.cfg.mask_ratio = float(method.mask_ratio or 0.0)
    if loader.cfg.mask_ratio and _recorded_occluded(cfg.data):
        warnings.append(f"{cfg.method}: the dataset was recorded under occlusion; the loader's mask_ratio "
                        f"{loader.cfg.mask_ratio} masks it again (--option mask_ratio=0 turns that off)")
    if method.batch_size % dist.world:
        raise MmdsError(f"--batch-size {method.batch_size} does not split over {dist.world} processes")
    loader.cfg.batch_size = method.batch_size // dist.world  # per process; the global batch is batch_size
    dist.broadcast_parameters(method)
    if getattr(method.export_encoder(), "channels_last", True):  # conv trunks: 1.17x a step on CPU (measured,
        method.to(memory_format=torch.channels_last)             # sagan a2c); GoT's patch embedding says False
    loader.set_kind(method.batch_kind)
    params = method.trainable()
    opt = torch.optim.Adam(params, lr=method.lr) if params else None
    gen = torch.Generator().manual_seed(cfg.seed + 1 + 1000 * dist.rank)
    return _State(method, params, opt, gen), mcfg, warnings


def _resolved(run: _Run, arch: str, data: _Data, mcfg: Any) -> dict:
    """``config.json``: the options as resolved, the method's and the loader's configs, the data."""
    loader = data.loader
    return {"config": run.cfg.to_dict(), "encoder": arch, "held_out_episodes": data.held,
            "method_config": dataclasses.asdict(mcfg) if mcfg else {},
            "loader": dataclasses.asdict(loader.cfg), "streams": data.streams, "image_size": list(loader.image_size),
            "dataset_fingerprint": data.fingerprint, "versions": versions(), "command": sys.argv,
            "world_size": run.dist.world, "precision": "bf16" if run.bf16 else "fp32", "action_dim": data.action_dim}


def _resume(run: _Run, data: _Data, st: _State) -> None:
    """Continue from ``checkpoint.pt``: weights, optimiser, step, every RNG and the data position."""
    dist = run.dist
    ck = load_checkpoint(run.ckpt_path, run.device)
    _check_resume(ck, run.cfg, run.out, data.fingerprint)
    st.method.load_state_dict(ck["model"])
    if st.opt is not None:
        st.opt.load_state_dict(ck["optimizer"])
    ranks = ck.get("ranks", [{"generator": ck["generator"], "loader_rng": ck["loader_rng"]}])
    if len(ranks) != dist.world:
        raise MmdsError(f"--resume: the checkpoint was written by {len(ranks)} process(es); resume with "
                        f"{len(ranks)}, not {dist.world}")
    st.gen.set_state(ranks[dist.rank]["generator"])
    torch.set_rng_state(ck["torch_rng"])
    data.loader.rng.bit_generator.state = ranks[dist.rank]["loader_rng"]
    st.step = int(ck["step"])


def _save_checkpoint(run: _Run, data: _Data, st: _State) -> None:
    """Every rank's generator and data position; rank 0 writes them with the model and optimiser."""
    ranks = run.dist.gather_objects({"generator": st.gen.get_state(), "loader_rng": st.data_position})
    if not run.dist.main:
        return
    write_checkpoint({"model": st.method.state_dict(), "optimizer": st.opt.state_dict() if st.opt else None,
                      "step": st.step, "generator": st.gen.get_state(), "torch_rng": torch.get_rng_state(),
                      "loader_rng": st.data_position, "ranks": ranks, "config": run.cfg.to_dict(),
                      "dataset_fingerprint": data.fingerprint}, run.ckpt_path)


def _train(run: _Run, data: _Data, st: _State, progress: Callable[[int], None] | None, t0: float) -> float:
    """Batches and updates until ``--steps`` (none for a method with nothing to train), with logs and
    checkpoints; returns the seconds spent computing."""
    cfg, dist = run.cfg, run.dist
    loss_fn = st.method.loss
    if cfg.compile and st.opt is not None:  # graph breaks (e.g. on the generator) run those parts eagerly
        loss_fn = torch.compile(st.method.loss, backend=cfg.compile_backend)
    log = MetricsLog(run.out, cfg.method, cfg.log_every, cfg.steps, t0, write=dist.main, tensorboard=cfg.tensorboard)
    batches = iter(data.loader) if st.opt is not None and st.step < cfg.steps else None  # prefetching thread
    compute, updates = 0.0, st.method.updates_per_batch
    try:
        while st.opt is not None and st.step < cfg.steps:
            batch = next(batches)
            st.data_position = batch.pop("rng_state")
            for _ in range(updates):
                if st.step >= cfg.steps:
                    break
                tc = time.perf_counter()
                metrics = _update(run, st, loss_fn, batch)
                compute += time.perf_counter() - tc
                st.step += 1
                log.write(st.step, metrics)
                if progress and dist.main:
                    progress(1)
            if dist.active:
                st.method.gather_batch(dist.gather_cat)  # e.g. every rank's keys into A2C's queue
            st.method.after_batch()
            if st.step % cfg.checkpoint_every < updates or st.step >= cfg.steps:
                _save_checkpoint(run, data, st)
    finally:
        log.close()
    return compute


def _update(run: _Run, st: _State, loss_fn: Callable, batch: dict) -> dict[str, float]:
    """One optimiser step of the method's loss (gradients averaged over the ranks); its metrics."""
    with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=run.bf16):
        loss, metrics = loss_fn(batch, st.gen)  # weights and optimiser state stay fp32
    if not run.dist.all_finite(loss.item()):
        last = run.ckpt_path if run.ckpt_path.exists() else "not written yet"
        raise MmdsRuntimeError(f"loss became {loss.item()} at step {st.step}: training stopped, the last good "
                               f"checkpoint is {last}; lower --lr or check the data")
    st.opt.zero_grad(set_to_none=True)
    loss.backward()
    run.dist.average_gradients(st.params)
    st.opt.step()
    st.method.after_step()
    return metrics


def _finish(run: _Run, data: _Data, st: _State, arch: str, warnings: list[str], compute: float, t0: float,
            in_sync: bool, protocol: dict | None) -> dict:
    """Rank 0 after training: the exported encoder, loss.png, the feature spread and summary.json."""
    cfg, out, loader = run.cfg, run.out, data.loader
    enc = st.method.export_encoder()
    encoders.export(enc, out / "encoder", method=cfg.method, frame_stack=cfg.frame_stack,
                    normalisation=outputs.normalisation(loader), dataset=str(Path(cfg.data).resolve()),
                    dataset_fingerprint=data.fingerprint, steps=st.step)
    outputs.plot_losses(out)
    fs = _spread(run, data, enc)
    warnings = warnings + outputs.spread_warnings(fs)
    wall = time.perf_counter() - t0
    summary = {"method": cfg.method, "encoder": arch, "steps": st.step, "seconds": round(wall, 2),
               "out": str(out.resolve()), "encoder_path": str((out / "encoder").resolve()),
               "final": outputs.last_metrics(out), "compute_seconds": round(compute, 2),
               "data_wait_seconds": round(loader.wait_seconds, 3),  # after the first (warm-up) batch
               "data_wait_fraction": round(loader.wait_seconds / max(compute, 1e-9), 4) if st.step else 0.0,
               "batches_waited_for": round(loader.wait_fraction, 3), "world_size": run.dist.world,
               "replicas_in_sync": in_sync, "feature_spread": fs, "warnings": warnings, "protocol": protocol}
    write_json_atomic(out / "summary.json", summary)
    return summary


#: options that shape what a run trains on or starts from: a resumed run must keep them
RESUME_FIXED = ("method", "encoder", "seed", "holdout", "options", "lr", "batch_size", "frame_stack", "streams",
                "modalities", "protocol", "event_t0", "no_attention", "precision")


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
    from mmds.datasets.layout import read_mmds_json  # pyarrow: only for a masking method

    c = ((read_mmds_json(Path(data)) or {}).get("config") or {})
    return bool(c.get("occlusion")) or "occlusion" in str(c.get("condition") or "").split("+")


def _spread(run: _Run, data: _Data, enc: torch.nn.Module) -> dict:
    """The exported encoder's feature spread on held-out frames vs a fresh build (same seed)."""
    view = BatchLoader(data.cache, dataclasses.replace(data.loader.cfg, pad=0, hflip=0.0, vflip=0.0, color_jitter=0.0,
                                                       mask_ratio=0.0, kind="obs", device="cpu"),
                       episodes=data.held or None)  # none held out: every (training) episode
    obs = view.frames(spread.evenly(view.valid))
    fresh = build_method(run.cfg, data.streams, data.rgb, data.loader.image_size, data.action_dim,
                         run.device)[0].export_encoder()
    return spread.report(enc, fresh, obs, data.held)
