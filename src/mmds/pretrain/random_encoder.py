"""``random``: an untrained encoder, exported the same way (the probe's and evaluation's floor)."""

from __future__ import annotations

from torch import nn


class RandomEncoder(nn.Module):
    batch_kind = "obs"

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder

    def trainable(self) -> list:
        return []  # nothing to train

    def export_encoder(self) -> nn.Module:
        return self.encoder
