"""Online evaluation of encoders: SAC and PPO agents, the evaluation runner, reports (`mmds eval`, `mmds report`)."""

from mmds.finetune.config import EvalConfig
from mmds.finetune.runner import evaluate

__all__ = ["EvalConfig", "evaluate"]
