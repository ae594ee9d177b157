"""``dissected``: DDM's encoder — one trunk per modality whose feature maps go through two separate
branches to the consistent and inconsistent features (DDM §3.2, Appendix B.1), merged per
modality and concatenated (Eq. 10).

For every stream i: m^i = trunk_i(o^i), the flattened feature maps (the paper's z^{M_i});
z_bar^i = C_i(m^i), z_hat^i = U_i(m^i), each branch ``Linear -> LayerNorm`` to ``feature_dim``
(50); z_tilde^i = z_bar^i + z_hat^i (Eq. 10). ``forward`` returns the DDM state
z = [z_tilde^1, ..., z_tilde^d] ``(B, d x feature_dim)``; :meth:`parts` returns the pieces.

Trunks (``trunk``): ``ddm`` (default, Appendix B.1: four convolutions with ReLU, 64 filters;
kernel 5 / stride 2 then three kernel 3 / stride 2 as in the authors' release; 64x6x6 maps at
128x128 inputs, 64x4x4 at 84x84), ``conv4`` (DrQ's conv stack, 32x35x35 maps at 84x84) or
``sagan`` (A2C's, average-pooled 512 channels). Initialisation as SAC-AE's ``weight_init``
(orthogonal Linear, delta-orthogonal conv, zero bias), which the authors' critic applies. The
``ddm`` trunk centres images and depth as DrQ does (``x - 0.5``; the release feeds [0, 1]): the
inputs' common level otherwise dominates the branches' first updates (feature spread after 200
steps on the demo data 0.10 -> 0.14 of the fresh encoder's; docs/pretrain.md).
"""

from __future__ import annotations

import torch
from torch import nn

from mmds import encoders
from mmds.encoders import module_key
from mmds.encoders.conv4 import drq_centre, drq_init
from mmds.encoders.inputs import InputNorm, channel_stats, folded_conv
from mmds.errors import MmdsError, choose

TRUNKS = ("ddm", "conv4", "sagan")


class DDMTrunk(nn.Module):
    """Appendix B.1's per-modality conv encoder: ``(B, C, H, W)`` -> flattened 64-channel maps."""

    def __init__(self, in_channels: int, image_size: tuple[int, int], filters: int = 64,
                 norm: InputNorm | None = None):
        super().__init__()
        self.norm = norm or InputNorm(torch.zeros(in_channels), torch.ones(in_channels))
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 5, stride=2), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=2), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=2), nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=2), nn.ReLU(),
        )
        if min(image_size) < 33:  # kernel 5 / stride 2, then three kernel 3 / stride 2
            raise MmdsError(f"DDM's trunk needs images of at least 33x33 pixels (got {image_size[0]}x{image_size[1]})"
                            ": collect with a larger --size, or use --encoder conv4")
        with torch.no_grad():
            self.out_dim = self.convs(torch.zeros(1, in_channels, *image_size)).numel()
        self.apply(drq_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs[1:](folded_conv(self.convs[0], self.norm, x)).flatten(1)


def _trunk(kind: str, key: str, channels: int, image_size, input_norm) -> tuple[nn.Module, int]:
    """(module mapping (B, C, H, W) -> (B, n), n) for one stream."""
    if kind == "ddm":
        t = DDMTrunk(channels, image_size, norm=InputNorm(*channel_stats({key: channels}, input_norm, drq_centre)))
        return t, t.out_dim
    if kind == "conv4":
        enc = encoders.build("conv4", {key: channels}, image_size, input_norm=input_norm)
        t = enc.trunks[module_key(key)]
        t.head = nn.Identity()  # only the conv maps are used: the branches replace conv4's own head
        with torch.no_grad():
            n = t.conv_features(torch.zeros(1, channels, *image_size)).shape[1]
        return _ConvFeatures(t), n
    enc = encoders.build("sagan", {key: channels}, image_size, input_norm=input_norm)
    return _Single(enc, key), enc.feature_dim


class _ConvFeatures(nn.Module):
    def __init__(self, trunk):
        super().__init__()
        self.trunk = trunk

    def forward(self, x):
        return self.trunk.conv_features(x)


class _Single(nn.Module):
    def __init__(self, enc, key):
        super().__init__()
        self.enc, self.key = enc, key

    def forward(self, x):
        return self.enc({self.key: x})


class DissectedEncoder(nn.Module):
    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], trunk: str = "ddm",
                 feature_dim: int = 50, input_norm: dict | None = None):
        super().__init__()
        if len(streams) < 2:
            raise MmdsError(f"DDM needs at least 2 modalities (image streams); got {list(streams)}")
        if trunk not in TRUNKS:
            raise choose("DDM trunk (--encoder)", trunk, TRUNKS)
        self.streams = list(streams)
        self.trunks, self.consistent, self.inconsistent = nn.ModuleDict(), nn.ModuleDict(), nn.ModuleDict()
        for k, c in streams.items():
            t, n = _trunk(trunk, k, c, image_size, input_norm)
            self.trunks[module_key(k)] = t
            self.consistent[module_key(k)] = self._branch(n, feature_dim)
            self.inconsistent[module_key(k)] = self._branch(n, feature_dim)
        self.part_dim = feature_dim
        self.feature_dim = feature_dim * len(streams)

    @staticmethod
    def _branch(n: int, dim: int) -> nn.Sequential:
        lin = nn.Linear(n, dim)
        nn.init.orthogonal_(lin.weight)
        nn.init.zeros_(lin.bias)
        return nn.Sequential(lin, nn.LayerNorm(dim))

    def parts(self, obs: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        """({stream: z_bar (B, F)}, {stream: z_hat (B, F)})."""
        zb, zh = {}, {}
        for k in self.streams:
            m = self.trunks[module_key(k)](obs[k])
            zb[k], zh[k] = self.consistent[module_key(k)](m), self.inconsistent[module_key(k)](m)
        return zb, zh

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        zb, zh = self.parts(obs)
        return torch.cat([zb[k] + zh[k] for k in self.streams], dim=1)  # Eq. 10, concatenated
