"""DeepMDP baseline (Gelada et al. 2019): one representation trained by latent transition and reward.

    z = f(o_t),  z' = sg(f_target(o_t+1))
    L = || T(z, a_t) - z' ||^2  +  (R(z, a_t) - r_t)^2          (deterministic latent model, MSE)
    f_target <- (1 - tau) f_target + tau f,  tau = 0.01          (a moving-average target against collapse)

T and R are MLPs (two hidden layers of 256, ReLU). Adam lr 1e-3.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.pretrain.augment import ema_update
from mmds.pretrain.registry import MethodBase, register_method


@dataclass
class DeepMDPConfig:
    lr: float = 1e-3
    batch_size: int = 128
    hidden: int = 256
    tau: float = 0.01
    reward_weight: float = 1.0


def mlp(i: int, o: int, h: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o))


@register_method("deepmdp", config=DeepMDPConfig, encoders=("conv4", "sagan", "got"), aux=True,
                 help="DeepMDP baseline, latent transition and reward")
class DeepMDP(MethodBase, nn.Module):
    """The encoder, its moving-average target, T and R (see the module docstring)."""

    batch_kind = "transition"

    def __init__(self, encoder: nn.Module, cfg: DeepMDPConfig, action_dim: int, **_):
        super().__init__()
        self.cfg, self.encoder = cfg, encoder
        d = encoder.feature_dim
        self.target = copy.deepcopy(encoder).requires_grad_(False)
        self.transition = mlp(d + action_dim, d, cfg.hidden)
        self.reward = mlp(d + action_dim, 1, cfg.hidden)

    def trainable(self) -> list[nn.Parameter]:
        return list(self.encoder.parameters()) + list(self.transition.parameters()) + list(self.reward.parameters())

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        z = self.encoder(batch["obs"])
        za = torch.cat([z, batch["action"]], dim=1)
        with torch.no_grad():
            z_next = self.target(batch["next_obs"])
        l_t = F.mse_loss(self.transition(za), z_next)
        l_r = F.mse_loss(self.reward(za).squeeze(1), batch["reward"])
        loss = l_t + self.cfg.reward_weight * l_r
        return loss, {"loss": loss.item(), "transition": l_t.item(), "reward": l_r.item()}

    def after_step(self) -> None:
        ema_update(self.target, self.encoder, self.cfg.tau)

    def export_encoder(self) -> nn.Module:
        return self.encoder
