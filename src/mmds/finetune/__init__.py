"""Online evaluation of encoders: SAC and PPO agents, the evaluation runner, reports (`mmds eval`, `mmds report`)."""

from mmds.finetune.runner import EvalConfig, evaluate

__all__ = ["EvalConfig", "evaluate"]
