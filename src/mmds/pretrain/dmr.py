"""DMR: decomposed multi-modality representations (co-features + per-modality noise).

Three branches: the co-feature encoder Phi_c over all streams concatenated on channels (early
fusion), and one noise encoder Phi_i per modality (stream). With z^c = Phi_c(o), h^i = Phi_i(o^i):

    z^i = z^c (+) h^i                                                   (Eq. 9)
    L_D = sum_i || D_i(z^c + h^i) - o^i ||_2                           (Eq. 10, per sample, batch mean)
    L_P = || P(z^c_t, a_t) - sg(z~^c_t+1) ||                            (Eq. 11)
    L_R = || R(z^c_t, a_t) - r_t ||                                     (Eq. 12)
    L_C = -log f(z^c_t, z~^c_t) / (f(z^c_t, z~^c_t) + sum_i sum_k f(z^c_k, h~^i_k))   (Eq. 13)
    f(a, b) = exp(<a, b> / tau), tau = 0.1

``~`` marks moving-average targets (tau_ema = 0.01) of Phi_c and Phi_i, as Eq. 13 says; Eq. 11's
next co-feature uses the same moving-average target (DeepMDP-style, against collapse). Eq. 13 is
computed as written (unnormalised dot products) through logsumexp; its gradient reaches Phi_c
(the released code detaches it, so the contrastive term never trained the encoder; tested here).
Loss: L_D + L_P + L_R + L_C with unit weights (options). Exported encoder: Phi_c.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.encoders import module_key
from mmds.pretrain.ae import StreamDecoder
from mmds.pretrain.augment import ema_update
from mmds.pretrain.deepmdp import mlp


@dataclass
class DMRConfig:
    lr: float = 1e-3
    batch_size: int = 128
    tau: float = 0.1  # temperature of Eq. 13
    ema: float = 0.01
    hidden: int = 256
    w_rec: float = 1.0
    w_transition: float = 1.0
    w_reward: float = 1.0
    w_contrastive: float = 1.0
    # Eq. 13 as written uses raw dot products; with 50-d tanh features <z, z~> / 0.1 reaches
    # hundreds and the term saturates at 0 (no gradient) within the first steps. normalize=True
    # scores cosine similarities instead (MoCo / CURL practice); off by default (the paper's form).
    normalize: bool = False


class DMR(nn.Module):
    batch_kind = "transition"

    def __init__(self, encoder: nn.Module, cfg: DMRConfig, streams: dict[str, int], image_size, action_dim: int,
                 build=None, **_):
        super().__init__()
        self.cfg, self.streams = cfg, dict(streams)
        self.co = encoder  # Phi_c, built with fuse=True (early fusion of all streams)
        d = encoder.feature_dim
        self.noise = nn.ModuleDict({module_key(k): build({k: c}, d) for k, c in streams.items()})  # Phi_i
        self.decoders = nn.ModuleDict({module_key(k): StreamDecoder(d, c, image_size) for k, c in streams.items()})
        self.transition = mlp(d + action_dim, d, cfg.hidden)
        self.reward = mlp(d + action_dim, 1, cfg.hidden)
        self.co_target = copy.deepcopy(self.co).requires_grad_(False)
        self.noise_target = copy.deepcopy(self.noise).requires_grad_(False)

    def trainable(self):
        return [p for n, p in self.named_parameters() if not n.startswith(("co_target.", "noise_target."))]

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        cfg, obs = self.cfg, batch["obs"]
        z = self.co(obs)  # (B, d)
        h = {k: self.noise[module_key(k)]({k: obs[k]}) for k in self.streams}
        l_d = sum((self.decoders[module_key(k)](z + h[k]) - obs[k]).flatten(1).norm(dim=1).mean() for k in self.streams)
        za = torch.cat([z, batch["action"]], dim=1)
        with torch.no_grad():
            z_next = self.co_target(batch["next_obs"])
            z_tgt = self.co_target(obs)
            h_tgt = [self.noise_target[module_key(k)]({k: obs[k]}) for k in self.streams]
        l_p = (self.transition(za) - z_next).norm(dim=1).mean()
        l_r = (self.reward(za).squeeze(1) - batch["reward"]).abs().mean()
        if cfg.normalize:
            z, z_tgt, h_tgt = F.normalize(z, dim=1), F.normalize(z_tgt, dim=1), [F.normalize(x, dim=1) for x in h_tgt]
        pos = (z * z_tgt).sum(1) / cfg.tau  # log f(z_t, z~_t), (B,)
        neg = torch.cat([(z * ht).sum(1) / cfg.tau for ht in h_tgt])  # log f(z_k, h~^i_k), all i, k
        l_c = (torch.logsumexp(torch.cat([pos[:, None], neg[None].expand(len(pos), -1)], 1), dim=1) - pos).mean()
        loss = cfg.w_rec * l_d + cfg.w_transition * l_p + cfg.w_reward * l_r + cfg.w_contrastive * l_c
        return loss, {"loss": loss.item(), "reconstruction": l_d.item(), "transition": l_p.item(),
                      "reward": l_r.item(), "contrastive": l_c.item()}

    def after_step(self) -> None:
        ema_update(self.co_target, self.co, self.cfg.ema)
        ema_update(self.noise_target, self.noise, self.cfg.ema)

    def export_encoder(self) -> nn.Module:
        return self.co
