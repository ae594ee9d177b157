"""Autoencoder baseline (A2C's "autoencoding"; SAC-AE's objective without the RL loss).

    z = f(o);  o_hat_m = g_m(z) for every stream m
    L = sum_m mean (o_hat_m - (o_m - mean_batch(o_m)))^2 + lambda_z ||z||^2,  lambda_z = 1e-6 (SAC-AE)

The decoders reconstruct each frame's deviation from the batch's mean frame (SAC-AE centres its
targets at 0.5 instead). A decoder that has to produce the scene's mean frame first learns it
through a gradient that is the same for every sample; through the encoder's Linear -> LayerNorm
that common gradient drowns the frame-to-frame variation of the features for hundreds of steps
(measured on cartpole: feature spread 0.03x the fresh encoder's after 200 steps with targets
centred at 0.5, 2.3x with the batch mean removed). The mean frame tells no two frames apart.

Decoder per stream: Linear(z -> 32 x H/4 x W/4), ReLU, two ConvTranspose(32, 32, 4, 2, 1) + ReLU,
Conv(32, C, 3, padding 1), resized to H x W. Adam lr 1e-3.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.pretrain.registry import MethodBase, register_method


@dataclass
class AEConfig:
    lr: float = 1e-3
    batch_size: int = 128
    latent_l2: float = 1e-6
    mean_frame: bool = True  # reconstruct deviations from the batch's mean frame (False: SAC-AE's raw frames)


class StreamDecoder(nn.Module):
    def __init__(self, feature_dim: int, channels: int, image_size: tuple[int, int], filters: int = 32):
        super().__init__()
        self.size = tuple(image_size)
        self.h0, self.w0 = -(-self.size[0] // 4), -(-self.size[1] // 4)
        self.fc = nn.Linear(feature_dim, filters * self.h0 * self.w0)
        self.net = nn.Sequential(
            nn.ReLU(), nn.ConvTranspose2d(filters, filters, 4, 2, 1), nn.ReLU(),
            nn.ConvTranspose2d(filters, filters, 4, 2, 1), nn.ReLU(), nn.Conv2d(filters, channels, 3, padding=1))
        self.filters = filters

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.fc(z).view(len(z), self.filters, self.h0, self.w0)
        return F.interpolate(self.net(x), size=self.size, mode="bilinear", align_corners=False)


@register_method("ae", config=AEConfig, encoders=("conv4", "sagan", "got"), aux=True,
                 help="autoencoder baseline, every stream reconstructed from the features")
class AutoEncoder(MethodBase, nn.Module):
    """The encoder and one decoder per stream (see the module docstring)."""

    batch_kind = "obs"

    def __init__(self, encoder: nn.Module, cfg: AEConfig, streams: dict[str, int], image_size, **_):
        super().__init__()
        self.cfg, self.encoder = cfg, encoder
        self.decoders = nn.ModuleDict({k.replace(".", "__"): StreamDecoder(encoder.feature_dim, c, image_size)
                                       for k, c in streams.items()})

    def trainable(self) -> list[nn.Parameter]:
        return list(self.parameters())

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        obs = batch["obs"]
        z = self.encoder(obs)
        metrics, total = {}, 0.0
        for key, x in obs.items():
            if key.replace(".", "__") not in self.decoders:  # the goal (nav): an input, not reconstructed
                continue
            target = x - x.mean(0, keepdim=True) if self.cfg.mean_frame else x
            rec = F.mse_loss(self.decoders[key.replace(".", "__")](z), target)
            metrics[f"rec/{key.split('.')[-1]}"] = rec.item()
            total = total + rec
        loss = total + self.cfg.latent_l2 * z.pow(2).sum(1).mean()
        return loss, {"loss": loss.item(), **metrics}

    def export_encoder(self) -> nn.Module:
        return self.encoder
