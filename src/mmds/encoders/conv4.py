"""``conv4``: the DrQ / SAC-AE pixel encoder, one trunk per modality, 50-d feature each.

Per stream (input ``(B, C, H, W)`` in [0, 1]): Conv(C, 32, 3, stride 2) + ReLU, three
Conv(32, 32, 3, stride 1) + ReLU, flatten, Linear -> 50, LayerNorm, tanh (SAC-AE, Yarats et al.
2019; DrQ keeps it). Streams are encoded separately and concatenated: ``feature_dim = 50 x streams``.
"""

from __future__ import annotations

import torch
from torch import nn

from mmds.encoders import module_key


class Conv4Trunk(nn.Module):
    def __init__(self, in_channels: int, image_size: tuple[int, int], feature_dim: int = 50, filters: int = 32):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 3, stride=2), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
        )
        with torch.no_grad():
            n = self.convs(torch.zeros(1, in_channels, *image_size)).numel()
        self.head = nn.Sequential(nn.Linear(n, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.convs(x).flatten(1))


class Conv4Encoder(nn.Module):
    """``forward(obs: {stream: (B, C, H, W)}) -> (B, 50 * len(streams))``; with ``fuse=True`` one
    trunk over the streams concatenated on channels (early fusion) -> ``(B, 50)``."""

    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], feature_dim: int = 50,
                 fuse: bool = False):
        super().__init__()
        self.streams, self.fuse = list(streams), fuse
        if fuse:
            self.trunks = nn.ModuleDict({"fused": Conv4Trunk(sum(streams.values()), image_size, feature_dim)})
        else:
            self.trunks = nn.ModuleDict({module_key(k): Conv4Trunk(c, image_size, feature_dim)
                                         for k, c in streams.items()})
        self.feature_dim = feature_dim * (1 if fuse else len(streams))

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.fuse:
            return self.trunks["fused"](torch.cat([obs[k] for k in self.streams], dim=1))
        return torch.cat([self.trunks[module_key(k)](obs[k]) for k in self.streams], dim=1)
