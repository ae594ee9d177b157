"""DMR: decomposed multi-modality representations (co-features + per-modality noise).

Three branches: the co-feature encoder Phi_c over all streams concatenated on channels (early
fusion), and one noise encoder Phi_i per modality (stream). With z^c = Phi_c(o), h^i = Phi_i(o^i):

    z^i = z^c (+) h^i                                                   (Eq. 9)
    L_D = sum_i || D_i(z^c + h^i) + mean_K(o^i) - o^i ||_2            (Eq. 10, per sample, batch mean)
    L_P = || P(z^c_t, a_t) - sg(z^c_t+1) ||                             (Eq. 11)
    L_R = || R(z^c_t, a_t) - r_t+1 ||                                   (Eq. 12)
    L_C = -log f(z^c_t, z~^c_t) / (f(z^c_t, z~^c_t) + sum_i sum_k f(z^c_t, h~^i_k))   (Eq. 13)
    f(a, b) = exp(sim(a, b) / tau), tau = 0.1

D_i reconstructs o^i from the batch's mean frame (it predicts the deviation from it; as for the
``ae`` baseline: fitting the scene's mean frame first drives every sample's gradient the same way
and flattens the co-features, measured). ``~`` marks moving-average targets (tau_ema = 0.05, the
release's) of Phi_c and Phi_i, as Eq. 13 says; Eq. 11's next co-feature z^c_t+1 is the online
encoder's, without gradient (the paper writes no ``~`` there; the release does the same). Eq. 13's
negatives compare the query z^c_t with the noise keys of every sample k of the batch (a B x dB
logit matrix): Fig. 7's similarity matrix has rows of one co-feature against every sample's noise
("each row ... similarities between the co-feature and itself, RGB noise, and DVS noise", over the
32 samples of K; its co-feature vs co-feature block is not part of the loss), and the release
builds the same logits; the typeset z^c_k would give every sample the same denominator. ``sim`` is
the cosine similarity by default (the release's; the literal dot product, ``similarity="dot"``,
saturates: with conv4's 50-d features <z, z~>/0.1 reaches hundreds, the loss is 0 and has no
gradient from the first step). Computed through logsumexp; its gradient reaches Phi_c (the release
detaches it, so its contrastive term never trained an encoder; tested here). Loss: L_D + L_P + L_R
+ L_C with unit weights (options). Exported encoder: Phi_c.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from mmds.encoders import module_key
from mmds.errors import choose
from mmds.pretrain.ae import StreamDecoder
from mmds.pretrain.augment import ema_update
from mmds.pretrain.registry import MethodBase, register_method

if TYPE_CHECKING:
    from mmds.pretrain.build import BuildContext

SIMILARITIES = ("cosine", "dot")


def release_head(i: int, o: int, h: int) -> nn.Sequential:
    """P and R "share the same structure" (Sec. 4.3); the paper gives none, the release's is this."""
    return nn.Sequential(nn.Linear(i, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, o))


@dataclass
class DMRConfig:
    lr: float = 1e-4  # the release's (the paper gives none)
    batch_size: int = 32  # the release's (Fig. 7: "a training batch of 32 samples")
    tau: float = 0.1  # temperature of Eq. 13
    ema: float = 0.05  # moving-average rate of the ~ targets (the release's momentum_tau)
    hidden: int = 512  # the release's prediction heads
    w_rec: float = 1.0
    w_transition: float = 1.0
    w_reward: float = 1.0
    w_contrastive: float = 1.0
    similarity: str = "cosine"  # sim() of Eq. 13: cosine (default) or dot (as typeset; saturates)
    mean_frame: bool = True  # D_i starts from the batch's mean frame (False: Eq. 10 as typeset)


def build_dmr(ctx: BuildContext) -> DMR:
    """Phi_c reads the concatenated modalities (conv4's early fusion); Phi_i: ``ctx.sub_encoder``."""
    encoder = ctx.encoder(fuse=True) if ctx.arch == "conv4" else ctx.encoder()
    return DMR(encoder, ctx.config, streams=ctx.streams, image_size=ctx.image_size, action_dim=ctx.action_dim,
               build=ctx.sub_encoder)


@register_method("dmr", config=DMRConfig, encoders=("conv4", "sagan"), aux=True,
                 help="DMR, co-features + per-modality noise, Eqs. 9-13", build=build_dmr)
class DMR(MethodBase, nn.Module):
    """Phi_c, the noise encoders Phi_i, decoders D_i, heads P and R, the ~ targets (module docstring)."""

    batch_kind = "transition"

    def __init__(self, encoder: nn.Module, cfg: DMRConfig, streams: dict[str, int], image_size: tuple[int, int],
                 action_dim: int, build: Callable[[dict[str, int], int], nn.Module], **_: object):
        super().__init__()
        if cfg.similarity not in SIMILARITIES:
            raise choose("dmr similarity", cfg.similarity, SIMILARITIES)
        self.cfg, self.streams = cfg, dict(streams)
        self.co = encoder  # Phi_c, built with fuse=True (early fusion of all streams)
        d = encoder.feature_dim
        self.noise = nn.ModuleDict({module_key(k): build({k: c}, d) for k, c in streams.items()})  # Phi_i
        self.decoders = nn.ModuleDict({module_key(k): StreamDecoder(d, c, image_size) for k, c in streams.items()})
        self.transition = release_head(d + action_dim, d, cfg.hidden)  # P (Eq. 11)
        self.reward = release_head(d + action_dim, 1, cfg.hidden)  # R (Eq. 12), the same structure
        self.co_target = copy.deepcopy(self.co).requires_grad_(False)
        self.noise_target = copy.deepcopy(self.noise).requires_grad_(False)

    def trainable(self) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if not n.startswith(("co_target.", "noise_target."))]

    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        cfg, obs = self.cfg, batch["obs"]
        z = self.co(obs)  # (B, d)
        h = {k: self.noise[module_key(k)]({k: obs[k]}) for k in self.streams}
        base = {k: obs[k].mean(0, keepdim=True) if cfg.mean_frame else 0.0 for k in self.streams}
        l_d = sum((self.decoders[module_key(k)](z + h[k]) + base[k] - obs[k]).flatten(1).norm(dim=1).mean()
                  for k in self.streams)  # Eq. 10 (D_i starting from the batch's mean frame)
        za = torch.cat([z, batch["action"]], dim=1)
        with torch.no_grad():
            z_next = self.co(batch["next_obs"])  # z^c_t+1, no gradient (Eq. 11)
            z_tgt = self.co_target(obs)  # z~^c_t
            h_tgt = torch.cat([self.noise_target[module_key(k)]({k: obs[k]}) for k in self.streams])  # h~^i_k, (dB, d)
        l_p = (self.transition(za) - z_next).norm(dim=1).mean()  # Eq. 11
        l_r = (self.reward(za).squeeze(1) - batch["reward"]).abs().mean()  # Eq. 12
        if cfg.similarity == "cosine":
            z, z_tgt, h_tgt = F.normalize(z, dim=1), F.normalize(z_tgt, dim=1), F.normalize(h_tgt, dim=1)
        pos = (z * z_tgt).sum(1, keepdim=True) / cfg.tau  # log f(z^c_t, z~^c_t), (B, 1)
        neg = z @ h_tgt.T / cfg.tau  # log f(z^c_t, h~^i_k) for every modality i and sample k, (B, dB)
        l_c = (torch.logsumexp(torch.cat([pos, neg], 1), dim=1) - pos[:, 0]).mean()  # Eq. 13
        loss = cfg.w_rec * l_d + cfg.w_transition * l_p + cfg.w_reward * l_r + cfg.w_contrastive * l_c
        return loss, {"loss": loss.item(), "reconstruction": l_d.item(), "transition": l_p.item(),
                      "reward": l_r.item(), "contrastive": l_c.item()}

    def after_step(self) -> None:
        ema_update(self.co_target, self.co, self.cfg.ema)
        ema_update(self.noise_target, self.noise, self.cfg.ema)

    def export_encoder(self) -> nn.Module:
        return self.co
