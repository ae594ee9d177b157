"""``sagan``: A2C's query / key encoder (Table 2) with the self-attention of its Algorithm 1.

Input: all streams concatenated on channels (early fusion), ``(B, C, H, W)`` in [0, 1].
Layers (Table 2): Conv(C, 64, 4, 2, 1), Conv(64, 128, 4, 2, 1), Conv(128, 256, 4, 2, 1),
Attention, Conv(256, 512, 4, 2, 1), Attention, Conv(512, 512, 4); LeakyReLU(0.1) after every
conv. §3.1.3 keeps the SAGAN discriminator's "parameters and settings except that all the
convolutional layers are initialized orthogonally": every convolution, the attention's 1x1 q / k /
v included, is initialised orthogonally (zero bias) and spectrally normalised (SAGAN, Zhang et al.
2019: spectral normalisation on every layer of the discriminator; one power iteration per
training forward pass, the stored estimate in eval mode). At 64x64 the last conv gives 1x1; at
other sizes its output is average-pooled to 1x1, so the feature is always 512-d.
``attention=False`` drops both attention layers (A2C's "attention-removed" ablation);
``spectral_norm=False`` drops the normalisation; ``input_norm`` normalises input channels inside
the module (A2C: ImageNet's mean / std on RGB, :mod:`mmds.encoders.inputs`).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm as _sn

from mmds.encoders.inputs import InputNorm, channel_stats
from mmds.errors import MmdsError


def sn_conv(i: int, o: int, k: int, s: int = 1, p: int = 0, sn: bool = True) -> nn.Module:
    """A convolution initialised orthogonally (zero bias), spectrally normalised when ``sn``."""
    layer = nn.Conv2d(i, o, k, s, p)
    nn.init.orthogonal_(layer.weight)
    nn.init.zeros_(layer.bias)
    return _sn(layer) if sn else layer


class SelfAttention(nn.Module):
    """Algorithm 1: q, k = Conv1x1(c, c/8)(m); v = Conv1x1(c, c)(m); A = softmax(q^T k) (SAGAN [13]);
    m' = alpha * (v A) + beta * m, with alpha initialised to 0 and beta to 1 (both trained)."""

    def __init__(self, c: int, sn: bool = True):
        super().__init__()
        self.q = sn_conv(c, max(1, c // 8), 1, sn=sn)
        self.k = sn_conv(c, max(1, c // 8), 1, sn=sn)
        self.v = sn_conv(c, c, 1, sn=sn)
        self.alpha = nn.Parameter(torch.zeros(1))
        self.beta = nn.Parameter(torch.ones(1))

    def forward(self, m: torch.Tensor) -> torch.Tensor:
        B, C, H, W = m.shape
        q = self.q(m).flatten(2)  # (B, C/8, N)
        k = self.k(m).flatten(2)  # (B, C/8, N)
        v = self.v(m).flatten(2)  # (B, C, N)
        A = torch.softmax(q.transpose(1, 2) @ k, dim=-1)  # (B, N, N): row i attends over pixels j
        out = (v @ A.transpose(1, 2)).view(B, C, H, W)  # each pixel: sum_j A[i, j] v_j
        return self.alpha * out + self.beta * m


class SaganEncoder(nn.Module):
    """``forward(obs: {stream: (B, C_k, H, W)}) -> (B, 512)``."""

    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], attention: bool = True,
                 feature_dim: int = 512, spectral_norm: bool = True, input_norm: dict | None = None):
        super().__init__()
        self.streams = list(streams)
        c = sum(streams.values())
        self.norm = InputNorm(*channel_stats(streams, input_norm, lambda k: 0.0))

        def conv(i, o, k=4, s=2, p=1):
            return [sn_conv(i, o, k, s, p, sn=spectral_norm), nn.LeakyReLU(0.1)]

        layers = [*conv(c, 64), *conv(64, 128), *conv(128, 256)]
        layers += [SelfAttention(256, spectral_norm)] if attention else []
        layers += conv(256, 512)
        layers += [SelfAttention(512, spectral_norm)] if attention else []
        layers += conv(512, feature_dim, k=4, s=1, p=0)
        h, w = image_size
        self.net = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.feature_dim = feature_dim
        if min(h, w) < 64:  # four stride-2 convs, then a 4x4 kernel
            raise MmdsError(f"the sagan encoder needs images of at least 64x64 pixels (got {h}x{w}): "
                            "collect with --size 64 or more, or use --encoder conv4")

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.norm(torch.cat([obs[k] for k in self.streams], dim=1))
        return self.pool(self.net(x)).flatten(1)
