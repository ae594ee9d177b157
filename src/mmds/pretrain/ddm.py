"""DDM: dissected dynamics modelling of consistent and inconsistent features, d >= 2 modalities.

With the ``dissected`` encoder (per-modality trunks, consistent z_bar^i and inconsistent z_hat^i
branches, z_tilde^i = z_bar^i + z_hat^i, Eq. 10):

    L_mp   = sum_i || F_i({z_bar^j_t | j != i}) - sg(z_bar^i_t) ||             (Eqs. 4, 8)
    L_tp   = sum_i || G_i({z_bar^j_t | j != i}, a_t) - sg(z_bar^i_t+1) ||^2    (Eqs. 5, 8)
    L_orth = sum_{i<j} (z_hat^i_t . z_hat^j_t)^2                              (Eqs. 7, 9)
    L_fp   = sum_i || P_i(z_tilde^i_t, a_t) - sg(z_tilde^i_t+1) ||^2           (Eq. 11)
    L_r    = || R(z_t, a_t) - r_t+1 ||,  z_t = [z_tilde^1_t, ..., z_tilde^d_t]  (Eq. 12)

summed with unit weights (Eq. 13 without the SAC terms, which ``mmds eval --aux ddm`` adds).
Every prediction target is without gradient (sg): Eq. 5's and Eq. 11's next-step features and
Eq. 4's other-modality feature alike. With a trainable target Eq. 4 is solved by a constant z_bar
(both sides collapse together; measured: features constant across frames within 200 steps), and
the authors' release detaches it too. Next-step targets come from the online encoder (no target
network, as in the release). Heads F_i, G_i, P_i and R are two fully connected layers with a
ReLU after the first (Appendix B.1; 512 hidden units as in the release). Norms are per sample,
averaged over the batch. Offline, training batches carry DDM's masking (Sec. 4.1 / Table A4: at
every time step one random modality loses a random ``mask_ratio`` = 20% rectangle; the loader's
``mask_ratio``); trained jointly with SAC (``mmds eval --aux ddm``) the masking is the
environment's ``--condition occlusion``, as in the paper. Exported encoder: the merged z_t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from mmds import encoders
from mmds.encoders import module_key
from mmds.pretrain.registry import MethodBase, register_method

if TYPE_CHECKING:
    from mmds.pretrain.build import BuildContext


@dataclass
class DDMConfig:
    lr: float = 1e-3  # Table A8
    batch_size: int = 128  # Table A8
    hidden: int = 512
    mask_ratio: float = 0.2  # Table A4's masking of one random modality per time step (0: off)
    w_mp: float = 1.0
    w_tp: float = 1.0
    w_orth: float = 1.0
    w_fp: float = 1.0
    w_r: float = 1.0


def head(i: int, o: int, h: int) -> nn.Sequential:
    """Appendix B.1: two fully connected layers, ReLU after the first."""
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


def build_ddm(ctx: BuildContext) -> DDM:
    """Per-modality trunks of the chosen architecture, dissected (Appendix B.1 with ``ddm`` trunks)."""
    encoder = encoders.build("dissected", ctx.streams, ctx.image_size, trunk=ctx.arch)
    return DDM(encoder, ctx.config, action_dim=ctx.action_dim)


@register_method("ddm", config=DDMConfig, encoders=("ddm", "conv4", "sagan"), auto_encoder="ddm", aux=True,
                 help="DDM, dissected consistent / inconsistent dynamics, Eqs. 4-12; paper encoder its ddm trunks",
                 build=build_ddm)
class DDM(MethodBase, nn.Module):
    """The heads F_i, G_i, P_i and R on the dissected encoder (see the module docstring)."""

    batch_kind = "transition"

    def __init__(self, encoder: nn.Module, cfg: DDMConfig, action_dim: int, **_: object):
        super().__init__()
        self.cfg, self.encoder = cfg, encoder
        ks, f, h = encoder.streams, encoder.part_dim, cfg.hidden
        d = len(ks)
        self.F = nn.ModuleDict({module_key(k): head((d - 1) * f, f, h) for k in ks})
        self.G = nn.ModuleDict({module_key(k): head((d - 1) * f + action_dim, f, h) for k in ks})
        self.P = nn.ModuleDict({module_key(k): head(f + action_dim, f, h) for k in ks})
        self.R = head(d * f + action_dim, 1, h)

    @property
    def mask_ratio(self) -> float:
        return self.cfg.mask_ratio

    def trainable(self) -> list[nn.Parameter]:
        return list(self.parameters())

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        cfg, ks, a = self.cfg, self.encoder.streams, batch["action"]
        zb, zh = self.encoder.parts(batch["obs"])
        with torch.no_grad():
            nb, nh = self.encoder.parts(batch["next_obs"])
        others = {k: torch.cat([zb[j] for j in ks if j != k], dim=1) for k in ks}
        l_mp = sum((self.F[module_key(k)](others[k]) - zb[k].detach()).norm(dim=1).mean() for k in ks)  # Eqs. 4, 8
        l_tp = sum((self.G[module_key(k)](torch.cat([others[k], a], 1)) - nb[k]).pow(2).sum(1).mean()
                   for k in ks)  # Eqs. 5, 8
        pairs = [(ks[i], ks[j]) for i in range(len(ks)) for j in range(i + 1, len(ks))]
        l_orth = sum((zh[p] * zh[q]).sum(1).pow(2).mean() for p, q in pairs)  # Eqs. 7, 9
        zt = {k: zb[k] + zh[k] for k in ks}  # Eq. 10
        l_fp = sum((self.P[module_key(k)](torch.cat([zt[k], a], 1)) - (nb[k] + nh[k])).pow(2).sum(1).mean()
                   for k in ks)  # Eq. 11
        z = torch.cat([zt[k] for k in ks], dim=1)
        l_r = (self.R(torch.cat([z, a], 1)).squeeze(1) - batch["reward"]).abs().mean()  # Eq. 12
        loss = cfg.w_mp * l_mp + cfg.w_tp * l_tp + cfg.w_orth * l_orth + cfg.w_fp * l_fp + cfg.w_r * l_r
        return loss, {"loss": loss.item(), "mp": l_mp.item(), "tp": l_tp.item(), "orth": l_orth.item(),
                      "fp": l_fp.item(), "r": l_r.item()}

    def export_encoder(self) -> nn.Module:
        return self.encoder
