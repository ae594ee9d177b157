"""Offline pretraining of visual encoders: one module per method and the shared trainer."""

from mmds.pretrain.trainer import METHODS, PretrainConfig, pretrain

__all__ = ["METHODS", "PretrainConfig", "pretrain"]
