"""Online evaluation of encoders: SAC and PPO agents, the evaluation runner, reports (`mmds eval`, `mmds report`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mmds.finetune.config import EvalConfig

if TYPE_CHECKING:
    from mmds.finetune.runner import evaluate

__all__ = ["EvalConfig", "evaluate"]


def __getattr__(name: str) -> Any:
    """``evaluate`` on first use: the options (:class:`EvalConfig`, what the CLI is made from) load no torch."""
    if name == "evaluate":
        from mmds.finetune.runner import evaluate  # torch

        return evaluate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
