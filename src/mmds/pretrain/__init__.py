"""Offline pretraining of visual encoders: one module per method (:mod:`mmds.pretrain.registry`)
and the shared trainer."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mmds.pretrain.config import PretrainConfig

if TYPE_CHECKING:
    from mmds.pretrain.trainer import METHODS, pretrain

__all__ = ["METHODS", "PretrainConfig", "pretrain"]


def __getattr__(name: str) -> Any:
    """The trainer's names, imported on first use: listing the methods (``mmds --help``) goes through
    this package's registry without loading torch."""
    if name in ("METHODS", "pretrain"):
        from mmds.pretrain import trainer  # torch: only when a name of the trainer is asked for

        return getattr(trainer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
