"""Deterministic per-channel input normalisation that lives inside an encoder (and so in its export).

``input_norm`` (an encoder keyword argument, stored in ``encoder.json``) maps a stream to the mean
and std of one frame's channels, e.g. ImageNet's for RGB (A2C Table 1):
``{"observation.images.fixed": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}}``.
They are tiled over the stacked frames of the stream. Streams it does not name get the
architecture's default (conv4: DrQ's ``x - 0.5`` for images and depth, nothing for event grids;
sagan: nothing). Training, ``mmds eval`` and ``mmds probe`` all feed the loader's [0, 1] images,
so the transform is applied exactly once, in the module, wherever the encoder is used.
"""

from __future__ import annotations

import torch
from torch import nn

IMAGENET = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def is_events(feature: str) -> bool:
    return feature.startswith("observation.events.")


def channel_stats(streams: dict[str, int], input_norm: dict | None, default_mean) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean (C,), std (C,))`` over the concatenated channels of ``streams`` (feature -> channels).
    ``default_mean(feature) -> float`` for streams ``input_norm`` does not name (std 1)."""
    means, stds = [], []
    for k, c in streams.items():
        spec = (input_norm or {}).get(k)
        if spec is None:
            means.append(torch.full((c,), float(default_mean(k))))
            stds.append(torch.ones(c))
            continue
        m, s = torch.tensor(spec["mean"], dtype=torch.float32), torch.tensor(spec["std"], dtype=torch.float32)
        if c % len(m) or len(m) != len(s) or (s <= 0).any():
            raise ValueError(f"input_norm for {k}: {len(m)} means / {len(s)} stds do not tile {c} channels")
        means.append(m.repeat(c // len(m)))
        stds.append(s.repeat(c // len(s)))
    return torch.cat(means), torch.cat(stds)


def folded_conv(conv: nn.Conv2d, norm: InputNorm, x: torch.Tensor) -> torch.Tensor:
    """``conv(norm(x))`` with the normalisation folded into the kernel: for an unpadded convolution
    ``W * ((x - m) / s) + b = (W / s) * x + (b - sum(W / s * m))`` exactly, one pass over the input
    fewer (the input is the largest tensor of an encoder's forward pass)."""
    if norm.identity or conv.padding != (0, 0) or conv.groups != 1:
        return conv(norm(x))
    w = conv.weight * norm.inv_std.view(1, -1, 1, 1)
    b = conv.bias - (w * norm.mean.view(1, -1, 1, 1)).sum(dim=(1, 2, 3))
    return nn.functional.conv2d(x, w, b, conv.stride, 0, conv.dilation)


class InputNorm(nn.Module):
    """``x -> (x - mean) / std`` per channel of a ``(B, C, H, W)`` input (buffers, not weights)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean.view(1, -1, 1, 1).clone(), persistent=False)
        self.register_buffer("inv_std", (1.0 / std).view(1, -1, 1, 1).clone(), persistent=False)
        self.identity = bool((mean == 0).all() and (std == 1).all())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.identity else (x - self.mean) * self.inv_std
