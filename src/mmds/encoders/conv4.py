"""``conv4``: the DrQ / SAC-AE pixel encoder, one trunk per modality, 50-d feature each.

Per stream (input ``(B, C, H, W)``, RGB and depth in [0, 1], event voxel grids E2VID-normalised):
centre images at 0 (``x - 0.5``, as DrQ's ``obs / 255 - 0.5``; event grids are already centred;
``input_norm`` replaces this per stream, see :mod:`mmds.encoders.inputs`),
Conv(C, 32, 3, stride 2) + ReLU, three Conv(32, 32, 3, stride 1) + ReLU, flatten,
Linear -> 50, LayerNorm, tanh (SAC-AE, Yarats et al. 2019; DrQ keeps it). Initialisation as
SAC-AE / DrQ's ``weight_init``: orthogonal Linear weights, delta-orthogonal conv kernels (ReLU
gain), zero biases. Streams are encoded separately and concatenated:
``feature_dim = 50 x streams``; ``fuse=True`` gives one trunk over the streams concatenated on
channels (early fusion, DMR's co-feature branch).
"""

from __future__ import annotations

import torch
from torch import nn

from mmds.encoders import module_key
from mmds.encoders.inputs import InputNorm, channel_stats, folded_conv, is_events


def drq_init(m: nn.Module) -> None:
    """SAC-AE / DrQ ``weight_init``: orthogonal Linear, delta-orthogonal conv (ReLU gain), zero bias."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Conv2d):
        nn.init.zeros_(m.weight)
        mid = m.weight.shape[2] // 2
        nn.init.orthogonal_(m.weight[:, :, mid, mid], gain=nn.init.calculate_gain("relu"))
        nn.init.zeros_(m.bias)


def drq_centre(feature: str) -> float:
    """What DrQ subtracts from a stream: 0.5 for images and depth in [0, 1], 0 for event grids."""
    return 0.0 if is_events(feature) else 0.5


class Conv4Trunk(nn.Module):
    """``(B, C, H, W)`` -> ``(B, feature_dim)``; ``norm`` (default DrQ's ``x - 0.5``) applied first."""

    def __init__(self, in_channels: int, image_size: tuple[int, int], feature_dim: int = 50, filters: int = 32,
                 norm: InputNorm | None = None):
        super().__init__()
        self.norm = norm or InputNorm(torch.full((in_channels,), 0.5), torch.ones(in_channels))
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 3, stride=2), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1), nn.ReLU(),
        )
        with torch.no_grad():
            n = self.convs(torch.zeros(1, in_channels, *image_size)).numel()
        self.head = nn.Sequential(nn.Linear(n, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.apply(drq_init)

    def conv_features(self, x: torch.Tensor) -> torch.Tensor:
        """The flattened conv output ``(B, n)`` (before the Linear -> LayerNorm -> tanh head); the
        input normalisation is folded into the first (unpadded) convolution."""
        return self.convs[1:](folded_conv(self.convs[0], self.norm, x)).flatten(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv_features(x))


class Conv4Encoder(nn.Module):
    """``forward(obs: {stream: (B, C, H, W)}) -> (B, 50 * len(streams))``; with ``fuse=True`` one
    trunk over the streams concatenated on channels (early fusion) -> ``(B, 50)``."""

    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], feature_dim: int = 50,
                 fuse: bool = False, input_norm: dict | None = None):
        super().__init__()
        self.streams, self.fuse = list(streams), fuse

        def norm(sub: dict[str, int]) -> InputNorm:
            return InputNorm(*channel_stats(sub, input_norm, drq_centre))

        if fuse:
            self.trunks = nn.ModuleDict({"fused": Conv4Trunk(sum(streams.values()), image_size, feature_dim,
                                                             norm=norm(streams))})
        else:
            self.trunks = nn.ModuleDict({module_key(k): Conv4Trunk(c, image_size, feature_dim, norm=norm({k: c}))
                                         for k, c in streams.items()})
        self.feature_dim = feature_dim * (1 if fuse else len(streams))

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.fuse:
            return self.trunks["fused"](torch.cat([obs[k] for k in self.streams], dim=1))
        return torch.cat([self.trunks[module_key(k)](obs[k]) for k in self.streams], dim=1)
