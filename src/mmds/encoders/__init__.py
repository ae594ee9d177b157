"""Encoder registry and the exported-encoder format (shared by pretraining and evaluation).

An exported encoder is a folder::

    encoder.json        {"format": "mmds-encoder/1", "arch", "kwargs", "streams": {feature: channels},
                         "frame_stack", "image_size", "normalisation", "feature_dim", "method", ...}
    model.safetensors   the weights

:func:`load` returns the module (eval mode) mapping an observation dict ``{feature: (B, C, H, W)}``
(normalised as the loader does) to ``(B, feature_dim)`` features, on CPU or GPU.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from mmds.errors import MmdsError, MmdsRuntimeError, choose

ENCODER_FORMAT = "mmds-encoder/1"


def module_key(feature: str) -> str:
    """A feature name as a ``ModuleDict`` key (which cannot contain dots)."""
    return feature.replace(".", "__")


def _conv4(streams, image_size, **kw):
    from mmds.encoders.conv4 import Conv4Encoder

    return Conv4Encoder(streams, image_size, **kw)


def _sagan(streams, image_size, **kw):
    from mmds.encoders.sagan import SaganEncoder

    return SaganEncoder(streams, image_size, **kw)


def _dissected(streams, image_size, **kw):
    from mmds.encoders.dissected import DissectedEncoder

    return DissectedEncoder(streams, image_size, **kw)


#: name -> builder(streams: {feature: channels}, image_size: (H, W), **kwargs) -> nn.Module with feature_dim
REGISTRY = {"conv4": _conv4, "sagan": _sagan, "dissected": _dissected}


def build(arch: str, streams: dict[str, int], image_size: tuple[int, int], **kwargs) -> nn.Module:
    if arch not in REGISTRY:
        raise choose("encoder", arch, list(REGISTRY), "encoders")
    enc = REGISTRY[arch](dict(streams), tuple(image_size), **kwargs)
    enc.mmds_config = {"arch": arch, "kwargs": kwargs, "streams": dict(streams), "image_size": list(image_size)}
    return enc


def export(encoder: nn.Module, path: str | Path, **extra) -> Path:
    """Write ``encoder`` (built by :func:`build`) to the folder ``path``; ``extra`` goes into encoder.json."""
    from safetensors.torch import save_file

    from mmds.datasets.layout import write_json_atomic

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    tmp = path / "model.safetensors.tmp"
    save_file(state, str(tmp))
    tmp.replace(path / "model.safetensors")
    cfg = dict(encoder.mmds_config, format=ENCODER_FORMAT, feature_dim=int(encoder.feature_dim), **extra)
    write_json_atomic(path / "encoder.json", cfg)  # written last: its presence means complete
    return path


def load(path: str | Path, device: str | torch.device = "cpu") -> nn.Module:
    """An exported encoder, in eval mode, on ``device``."""
    from safetensors.torch import load_file

    path = Path(path)
    if not (path / "encoder.json").is_file() and (path / "encoder" / "encoder.json").is_file():
        path = path / "encoder"  # a pretraining run folder: its exported encoder
    cfg_path = path / "encoder.json"
    if not cfg_path.is_file():
        raise MmdsError(f"{path} is not an exported encoder (no encoder.json): pass the encoder/ folder of a "
                        "`mmds pretrain` run (or the run folder)")
    cfg = json.loads(cfg_path.read_text())
    if cfg.get("format") != ENCODER_FORMAT:
        raise MmdsError(f"{cfg_path}: unknown format {cfg.get('format')!r} (expected {ENCODER_FORMAT})")
    enc = build(cfg["arch"], cfg["streams"], tuple(cfg["image_size"]), **cfg.get("kwargs", {}))
    try:
        enc.load_state_dict(load_file(str(path / "model.safetensors")))
    except (RuntimeError, OSError) as exc:
        raise MmdsRuntimeError(f"{path}: weights do not match encoder.json ({str(exc).splitlines()[0]})") from None
    enc.mmds_config = {k: v for k, v in cfg.items()}
    return enc.to(device).eval()
