"""Encoder registry and the exported-encoder format (shared by pretraining and evaluation).

An exported encoder is a folder::

    encoder.json        {"format": "mmds-encoder/1", "arch", "kwargs", "streams": {feature: channels},
                         "frame_stack", "image_size", "normalisation", "feature_dim", "method", ...}
    model.safetensors   the weights

:func:`load` returns the module (eval mode) mapping an observation dict ``{feature: (B, C, H, W)}``
(normalised as the loader does) to ``(B, feature_dim)`` features, on CPU or GPU. An encoder whose
``uses_goal`` is true (``got``) also reads ``obs["observation.goal"]`` ``(B, 2)``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mmds.config import from_dict, opt
from mmds.errors import MmdsError, MmdsRuntimeError, choose
from mmds.kinds import JSON_INT, PLAIN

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


def _got(streams, image_size, **kw):
    from mmds.encoders.got import GoTEncoder

    return GoTEncoder(streams, image_size, **kw)


#: name -> builder(streams: {feature: channels}, image_size: (H, W), **kwargs) -> nn.Module with feature_dim
REGISTRY = {"conv4": _conv4, "sagan": _sagan, "dissected": _dissected, "got": _got}


def build(arch: str, streams: dict[str, int], image_size: tuple[int, int], **kwargs) -> nn.Module:
    if arch not in REGISTRY:
        raise choose("encoder", arch, list(REGISTRY), "encoders")
    enc = REGISTRY[arch](dict(streams), tuple(image_size), **kwargs)
    enc.mmds_config = {"arch": arch, "kwargs": kwargs, "streams": dict(streams), "image_size": list(image_size)}
    return enc


def export(encoder: nn.Module, path: str | Path, **extra) -> Path:
    """Write ``encoder`` (built by :func:`build`) to the folder ``path``; ``extra`` goes into encoder.json."""
    from safetensors.torch import save_file

    from mmds.fsio import write_json_atomic

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    tmp = path / "model.safetensors.tmp"
    save_file(state, str(tmp))
    tmp.replace(path / "model.safetensors")
    cfg = dict(encoder.mmds_config, format=ENCODER_FORMAT, feature_dim=int(encoder.feature_dim), **extra)
    write_json_atomic(path / "encoder.json", cfg)  # written last: its presence means complete
    return path


MAX_SIDE, MAX_CHANNELS, MAX_STREAMS, MAX_WIDTH = 512, 64, 16, 8192
GOT_LIMITS = {"width": 1024, "blocks": 12, "heads": 16}
_FEATURE = re.compile(r"observation\.(images|events)\.[A-Za-z0-9_]{1,64}")


@dataclass
class EncoderFile:
    """``encoder.json`` read as a typed model (strict JSON kinds; every key known): what an export
    wrote, from :func:`build` and the exporter's extras (method, frame stack, normalisation, ...)."""

    LABEL = "an encoder.json"

    format: str = opt(help="mmds-encoder/1.")
    arch: str = opt(help="The architecture (a key of REGISTRY).")
    streams: dict = opt(help="Input feature -> stacked channels.", kind=PLAIN)
    image_size: list = opt(help="[height, width] in pixels.", kind=PLAIN)
    kwargs: dict = opt({}, "The architecture's build options.", kind=PLAIN)
    feature_dim: int | None = opt(None, "Feature size.", kind=JSON_INT, bounds=(1, MAX_WIDTH))
    method: str | None = opt(None, "The pretraining method (or --encoder kind) that made it.")
    frame_stack: int | None = opt(None, "Frames stacked per input.", kind=JSON_INT, bounds=(1, 64))
    normalisation: dict | None = opt(None, "Per-feature input normalisation the loader applied.", kind=PLAIN)
    dataset: str | None = opt(None, "The dataset it was trained on.")
    dataset_fingerprint: str | None = opt(None, "That dataset's cache fingerprint.")
    steps: int | None = opt(None, "Pretraining steps.", kind=JSON_INT, bounds=(0, None))


def check_config(cfg: object, where: Path) -> None:
    """An encoder.json from anywhere is data: read through :class:`EncoderFile`, then its architecture,
    streams, image size and any integer in its kwargs are bounded before anything is built (a hostile
    one must not allocate gigabytes)."""
    def bad(what: str) -> MmdsRuntimeError:
        return MmdsRuntimeError(f"{where}: {what}: not an encoder mmds exported (refusing to build it)")

    if not isinstance(cfg, dict):
        raise bad("not a JSON object")
    if cfg.get("format") != ENCODER_FORMAT:
        raise MmdsError(f"{where}: unknown format {str(cfg.get('format'))[:40]!r} (expected {ENCODER_FORMAT})")
    try:
        from_dict(EncoderFile, cfg, str(where), check=False)
    except MmdsError as exc:
        raise MmdsRuntimeError(f"{exc}: not an encoder mmds exported (refusing to build it)") from None
    norm = cfg.get("normalisation") or {}
    if not all(isinstance(n, dict) and isinstance(n.get("kind"), str) for n in norm.values()):
        raise bad("normalisation must map features to {kind: ...}")
    for f, n in norm.items():  # a depth range scales every frame: 0, negative or non-finite is never right
        for k in ("clip", "depth_max"):
            v = n.get(k)
            if v is not None and not (type(v) in (int, float) and math.isfinite(v) and v > 0):
                raise bad(f"normalisation.{str(f)[:60]}.{k} {str(v)[:40]} is not a positive finite depth in metres")
    if cfg.get("arch") not in REGISTRY:
        raise bad(f"arch {str(cfg.get('arch'))[:40]!r} is not one of {', '.join(REGISTRY)}")
    streams, size, kwargs = cfg.get("streams"), cfg.get("image_size"), cfg.get("kwargs", {})
    if not isinstance(streams, dict) or not 1 <= len(streams) <= MAX_STREAMS or not all(
            isinstance(k, str) and _FEATURE.fullmatch(k) and type(c) is int and 1 <= c <= MAX_CHANNELS
            for k, c in streams.items()):
        raise bad(f"streams must map 1 to {MAX_STREAMS} observation.images|events.<name> features to 1 to "
                  f"{MAX_CHANNELS} channels")
    if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int and 16 <= v <= MAX_SIDE for v in size)):
        raise bad(f"image_size must be [H, W] with sides from 16 to {MAX_SIDE}")
    if not isinstance(kwargs, dict):
        raise bad("kwargs is not an object")

    def ints(v: object) -> list[int]:
        if isinstance(v, dict):
            return [i for x in v.values() for i in ints(x)]
        if isinstance(v, list):
            return [i for x in v for i in ints(x)]
        return [v] if type(v) is int else []

    if any(abs(i) > MAX_WIDTH for i in ints(kwargs)):
        raise bad(f"an integer in kwargs is above {MAX_WIDTH}")
    for key, hi in GOT_LIMITS.items() if cfg["arch"] == "got" else ():  # depth x width is what costs memory
        v = kwargs.get(key)
        if v is not None and not (type(v) is int and 1 <= v <= hi):
            raise bad(f"got's {key} must be an integer from 1 to {hi}")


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
    try:
        cfg = json.loads(cfg_path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise MmdsRuntimeError(f"{cfg_path}: not valid JSON ({str(exc)[:80]})") from None
    check_config(cfg, cfg_path)
    weights, unread = {}, None
    try:
        weights = load_file(str(path / "model.safetensors"))
    except (RuntimeError, OSError) as exc:
        unread = exc  # reported after the config's own problems
    try:
        enc = _build_for(weights, cfg["arch"], cfg["streams"], tuple(cfg["image_size"]), **cfg.get("kwargs", {}))
    except (TypeError, ValueError, KeyError, ZeroDivisionError, RuntimeError, MmdsError) as exc:
        raise MmdsRuntimeError(f"{cfg_path}: does not describe an encoder mmds builds ({type(exc).__name__}: "
                               f"{str(exc)[:100]})") from None
    try:
        if unread is not None:
            raise unread
        enc.load_state_dict(weights)
    except (RuntimeError, OSError) as exc:
        raise MmdsRuntimeError(f"{path}: weights do not match encoder.json ({str(exc).splitlines()[0]})") from None
    enc.mmds_config = {k: v for k, v in cfg.items()}
    return enc.to(device).eval()


#: the initialisers encoders and torch's layers call while they are built (torch.nn.init)
_INITS = ("orthogonal_", "kaiming_uniform_", "kaiming_normal_", "xavier_uniform_", "xavier_normal_", "uniform_",
          "normal_", "trunc_normal_", "zeros_", "ones_", "constant_")


def _build_for(weights: dict, arch: str, streams: dict, image_size: tuple, **kwargs) -> nn.Module:
    """:func:`build` without its random initialisation, for ``weights`` that overwrite every parameter
    and persistent buffer (``load_state_dict`` is strict): ``torch.nn.init``'s initialisers do nothing
    while it builds (the pattern of transformers' ``no_init_weights``). Buffers computed from the
    config (input normalisation) are built as usual."""
    from torch.nn import init

    saved = {name: getattr(init, name) for name in _INITS}
    try:
        for name in _INITS:
            setattr(init, name, _keep)
        enc = build(arch, streams, image_size, **kwargs)
    finally:
        for name, fn in saved.items():
            setattr(init, name, fn)
    missing = ({n for n, _ in enc.named_parameters()} | set(enc.state_dict())) - set(weights)
    if missing:  # load_state_dict will refuse these weights: say so from a properly built encoder
        return build(arch, streams, image_size, **kwargs)
    return enc


def _keep(tensor: torch.Tensor, *args, **kwargs) -> torch.Tensor:
    return tensor


def fold(encoder: nn.Module) -> nn.Module:
    """A copy of ``encoder`` (built by :func:`build` or :func:`load`) for inference: every
    parametrisation (spectral norm) computed once into a plain weight, in eval mode, without gradients.
    The same features as ``encoder.eval()`` (its parametrised weight is what the folded one holds),
    without the per-forward normalisation. The copy is built afresh, not deep-copied: a deep copy
    shares torch's per-module parametrisation classes, and removing one from the copy would break
    the original."""
    from torch.nn.utils import parametrize

    cfg = encoder.mmds_config
    weights = {k: v.detach() for k, v in encoder.state_dict().items()}
    out = _build_for(weights, cfg["arch"], cfg["streams"], tuple(cfg["image_size"]), **cfg.get("kwargs", {}))
    out.load_state_dict(weights)
    out.mmds_config = dict(cfg)
    out = out.to(next(encoder.parameters()).device).eval()
    with torch.no_grad():
        for m in list(out.modules()):  # listed first: removing a parametrisation changes the module tree
            if parametrize.is_parametrized(m):
                for name in list(m.parametrizations):
                    parametrize.remove_parametrizations(m, name, leave_parametrized=True)
    return out.requires_grad_(False)
