"""Methods and their encoders, built from a :class:`~mmds.pretrain.config.PretrainConfig`.

Used by the trainer and by ``mmds eval --aux`` (which trains a method's losses jointly with SAC),
so both build exactly the same modules. What differs per method is its registry entry
(:mod:`mmds.pretrain.registry`): the encoders it accepts, the one ``--encoder auto`` picks (the
paper's), and its build hook, which receives a :class:`BuildContext`:

| method | auto encoder | why |
|---|---|---|
| a2c | sagan | A2C Table 2 (SAGAN discriminator with self-attention) |
| ddm | dissected, ``ddm`` trunks | DDM Appendix B.1 (per-modality 4-conv trunks, two branches) |
| dmr, curl, ae, deepmdp, random | conv4 | the 4-layer CNN of DMR [46] / DrQ / SAC-AE / CURL |

``--encoder got`` (the goal-guided transformer, nav datasets) applies to the methods that treat the
encoder as a black box: curl, ae, deepmdp and random (a2c's attention is sagan's, dmr and ddm build
conv trunks per modality).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from mmds import encoders
from mmds.config import from_dict
from mmds.errors import MmdsError
from mmds.pretrain import registry
from mmds.pretrain.registry import MethodEntry, PretrainMethod

if TYPE_CHECKING:
    from mmds.pretrain.config import PretrainConfig


@dataclass
class BuildContext:
    """What a method's build hook receives: the run's settings, resolved, and encoder builders."""

    cfg: PretrainConfig
    arch: str  # the resolved --encoder (for ddm: its trunks)
    config: Any  # the method's config dataclass instance (None: no options)
    streams: dict[str, int]  # feature -> input channels (stacked)
    rgb: list[str]  # the RGB features among them
    image_size: tuple[int, int]
    action_dim: int
    n_frames: int | None  # distinct training frames (None: not known, e.g. eval --aux)

    @property
    def seed(self) -> int:
        return self.cfg.seed

    def encoder(self, **kwargs: Any) -> nn.Module:
        """The ``arch`` encoder over every stream, with ``--no-attention`` applied and ``kwargs``."""
        base = {"attention": False} if self.cfg.no_attention else {}
        return encoders.build(self.arch, self.streams, self.image_size, **base, **kwargs)

    def sub_encoder(self, streams: dict[str, int], dim: int) -> nn.Module:
        """An ``arch`` encoder of ``streams`` alone whose features have ``dim`` dimensions (DMR's Phi_i)."""
        sub = encoders.build(self.arch, streams, self.image_size)
        if sub.feature_dim != dim:
            raise MmdsError(f"{self.cfg.method}: per-modality {self.arch} encoders give {sub.feature_dim}-d "
                            f"features, the co-feature encoder {dim}-d")
        return sub


def resolve_encoder(method: str, encoder: str, no_attention: bool = False) -> str:
    """``--encoder`` for ``method`` (``auto`` -> the paper's), checked."""
    entry = registry.get(method)
    enc = entry.auto_encoder if encoder == "auto" else encoder
    if enc not in entry.encoders:
        raise MmdsError(f"--encoder {encoder!r} does not apply to {method}: choose auto, {', '.join(entry.encoders)}")
    if no_attention and enc != "sagan":
        raise MmdsError(f"--no-attention removes sagan's self-attention layers; --encoder {enc} has none "
                        "(use --encoder sagan)")
    return enc


def method_config(cfg: PretrainConfig, entry: MethodEntry) -> Any:
    """The method's config dataclass from ``--option``s, ``--lr`` and ``--batch-size`` (None: a
    method without options, whose ``--option``s, ``--lr`` and ``--batch-size`` go unused)."""
    if entry.config is None:
        return None
    mcfg = from_dict(entry.config, cfg.options, "--option", check=False, label=cfg.method)
    if cfg.lr is not None:
        mcfg.lr = cfg.lr
    if cfg.batch_size is not None:
        mcfg.batch_size = cfg.batch_size
    return mcfg


def build_method(cfg: PretrainConfig, streams: dict[str, int], rgb: list[str], image_size: tuple[int, int],
                 action_dim: int, device: torch.device | str, n_frames: int | None = None) -> tuple[nn.Module, Any]:
    """(method module on ``device``, its config). ``streams``: feature -> input channels (stacked);
    ``rgb``: the RGB features among them; ``n_frames``: distinct training frames (A2C's queue cap)."""
    entry = registry.get(cfg.method)
    arch = resolve_encoder(cfg.method, cfg.encoder, cfg.no_attention)
    mcfg = method_config(cfg, entry)
    ctx = BuildContext(cfg, arch, mcfg, streams, rgb, image_size, action_dim, n_frames)
    torch.manual_seed(cfg.seed)  # the same initial weights for the trainer, eval --aux and the spread check
    module = entry.create(ctx)
    if not isinstance(module, nn.Module) or not isinstance(module, PretrainMethod):
        raise TypeError(f"method {cfg.method}: {type(module).__name__} is not an nn.Module with every member of "
                        "mmds.pretrain.registry.PretrainMethod")
    if module.batch_kind not in registry.BATCH_KINDS:
        raise TypeError(f"method {cfg.method}: batch_kind {module.batch_kind!r} is not one of {registry.BATCH_KINDS}")
    return module.to(device), mcfg
