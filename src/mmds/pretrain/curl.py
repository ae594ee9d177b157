"""CURL baseline (Laskin et al. 2020): InfoNCE with a bilinear similarity and a momentum key encoder.

    q = f_q(aug1(o)), k = sg(f_k(aug2(o)))
    logits = q W k^T (B x B), positives on the diagonal     L = CE(logits - max, arange(B))
    f_k <- (1 - tau) f_k + tau f_q,  tau = 0.05

Augmentation: DrQ random shift (pad 4) per view, the same for every stream of a view. CURL's
defaults: Adam lr 1e-3 (encoder and W), batch 512 in the paper (256 here by default, CPU-sized).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.pretrain.augment import ema_update, random_shift
from mmds.pretrain.registry import MethodBase, register_method


@dataclass
class CURLConfig:
    lr: float = 1e-3
    batch_size: int = 256
    tau: float = 0.05
    pad: int = 4


@register_method("curl", config=CURLConfig, encoders=("conv4", "sagan", "got"), aux=True,
                 help="CURL baseline, bilinear InfoNCE with a momentum key encoder")
class CURL(MethodBase, nn.Module):
    """f_q, the momentum f_k and the bilinear W (see the module docstring)."""

    batch_kind = "obs"

    def __init__(self, encoder: nn.Module, cfg: CURLConfig, **_):
        super().__init__()
        self.cfg = cfg
        self.encoder_q = encoder
        self.encoder_k = copy.deepcopy(encoder).requires_grad_(False)
        self.W = nn.Parameter(torch.rand(encoder.feature_dim, encoder.feature_dim) * 0.01)

    def trainable(self) -> list[nn.Parameter]:
        return list(self.encoder_q.parameters()) + [self.W]

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        q = self.encoder_q(random_shift(batch["obs"], self.cfg.pad, gen))
        with torch.no_grad():
            k = self.encoder_k(random_shift(batch["obs"], self.cfg.pad, gen))
        logits = q @ self.W @ k.T  # bilinear similarity
        logits = logits - logits.max(dim=1, keepdim=True).values
        loss = F.cross_entropy(logits, torch.arange(len(q), device=q.device))
        return loss, {"loss": loss.item(), "contrastive_acc": (logits.argmax(1) == torch.arange(len(q))).float()
                      .mean().item()}

    def after_step(self) -> None:
        ema_update(self.encoder_k, self.encoder_q, self.cfg.tau)

    def export_encoder(self) -> nn.Module:
        return self.encoder_q
