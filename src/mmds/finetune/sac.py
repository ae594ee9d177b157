"""Soft actor-critic (Haarnoja et al. 2018) on encoder features, DrQ-style for pixels.

Actor and critic each start with a trunk ``Linear(F, 50) -> LayerNorm -> tanh`` (DrQ-v2), so any
encoder's features (conv4 50-d per stream, sagan 512-d, state) enter at the same scale. Double Q
with target networks, tanh-squashed Gaussian policy, automatic entropy temperature (target
entropy -|A|). ``encoder`` is ``None`` when features are given (frozen encoders, state, blind:
features are cached in the replay buffer), or the module fine-tuned DrQ-style: random shift
(pad 4) on o_t and o_t+1, the critic's gradient trains it, the actor sees detached features; as
in DrQ-v2 the target critic reads the online encoder's features of o_t+1 (no target encoder: one
encoder pass fewer per update). Defaults: DrQ (Kostrikov et al. 2020) Table 1.

Losses (DrQ Eq. 2-3 with K = M = 1):
  y        = r + γ d (min_j Q'_j(h'_t+1, a') - α log π(a' | h_t+1)),   a' ~ π(h_t+1)
  L_critic = Σ_j (Q_j(h_t, a_t) - y)^2
  L_actor  = α log π(a | sg(h_t)) - min_j Q_j(sg(h_t), a),              a ~ π(sg(h_t))
  L_alpha  = -α (log π(a | sg(h_t)) + H_target)
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.pretrain.augment import ema_update, random_shift


@dataclass
class SACConfig:
    lr: float = 1e-3
    batch_size: int = 512
    hidden: int = 1024
    trunk_dim: int = 50
    discount: float = 0.99
    init_temperature: float = 0.1
    critic_tau: float = 0.01
    actor_update_every: int = 2
    target_update_every: int = 2
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    shift_pad: int = 4
    replay_size: int = 100_000
    seed_steps: int = 1000  # agent steps of uniform random actions before learning


def _trunk(feature_dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(feature_dim, out), nn.LayerNorm(out), nn.Tanh())


def _mlp(i: int, hidden: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, o))


class Actor(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, cfg: SACConfig):
        super().__init__()
        self.trunk, self.pi = _trunk(feature_dim, cfg.trunk_dim), _mlp(cfg.trunk_dim, cfg.hidden, 2 * action_dim)
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def forward(self, h: torch.Tensor, deterministic: bool = False, gen: torch.Generator | None = None):
        """(action in [-1, 1], log π(action)); deterministic: tanh(mean), log π None."""
        mu, log_std = self.pi(self.trunk(h)).chunk(2, dim=-1)
        if deterministic:
            return torch.tanh(mu), None
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        eps = torch.randn(mu.shape, generator=gen, device=mu.device) if gen is not None else torch.randn_like(mu)
        u = mu + std * eps
        a = torch.tanh(u)
        # log N(u; mu, std) - log |d tanh(u) / du|, summed over action dims
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp


class Critic(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, cfg: SACConfig):
        super().__init__()
        self.trunk = _trunk(feature_dim, cfg.trunk_dim)
        self.q1 = _mlp(cfg.trunk_dim + action_dim, cfg.hidden, 1)
        self.q2 = _mlp(cfg.trunk_dim + action_dim, cfg.hidden, 1)

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.trunk(h), a], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class SAC(nn.Module):
    """``act(obs)`` and ``update(batch)``; obs are features ``(B, F)`` or, with an encoder, the
    encoder's input dict ``{feature: (B, C, H, W)}``."""

    def __init__(self, feature_dim: int, action_dim: int, cfg: SACConfig, encoder: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = encoder
        self.actor = Actor(feature_dim, action_dim, cfg)
        self.critic = Critic(feature_dim, action_dim, cfg)
        self.critic_target = copy.deepcopy(self.critic)
        for p in self.critic_target.parameters():
            p.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_temperature)))
        self.target_entropy = -float(action_dim)
        critic_params = list(self.critic.parameters()) + (list(encoder.parameters()) if encoder is not None else [])
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(critic_params, lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, betas=(0.5, 0.999))
        self.updates = 0

    def features(self, obs) -> torch.Tensor:
        return obs if self.encoder is None else self.encoder(obs)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, gen: torch.Generator | None = None) -> torch.Tensor:
        return self.actor(self.features(obs), deterministic, gen)[0]

    def update(self, obs, action, reward, discount, next_obs, gen: torch.Generator | None = None) -> dict:
        cfg = self.cfg
        if self.encoder is not None:  # DrQ: independent random shifts of o_t and o_t+1
            obs, next_obs = random_shift(obs, cfg.shift_pad, gen), random_shift(next_obs, cfg.shift_pad, gen)
        alpha = self.log_alpha.exp().detach()
        h = self.features(obs)
        with torch.no_grad():
            h_next = self.features(next_obs)
            a_next, logp_next = self.actor(h_next, gen=gen)
            q1_t, q2_t = self.critic_target(h_next, a_next)
            y = reward + cfg.discount * discount * (torch.min(q1_t, q2_t) - alpha * logp_next)
        q1, q2 = self.critic(h, action)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        m = {"critic_loss": critic_loss.item(), "q": q1.mean().item()}
        if self.updates % cfg.actor_update_every == 0:
            hd = h.detach()  # the actor never trains the encoder
            a, logp = self.actor(hd, gen=gen)
            q1_pi, q2_pi = self.critic(hd, a)
            actor_loss = (alpha * logp - torch.min(q1_pi, q2_pi)).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            alpha_loss = -(self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            m |= {"actor_loss": actor_loss.item(), "alpha": alpha.item(), "entropy": -logp.mean().item()}
        if self.updates % cfg.target_update_every == 0:
            ema_update(self.critic_target, self.critic, cfg.critic_tau)
        self.updates += 1
        return m

    def optim_state(self) -> dict:
        return {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict(),
                "alpha": self.alpha_opt.state_dict(), "updates": self.updates}

    def load_optim_state(self, s: dict) -> None:
        self.actor_opt.load_state_dict(s["actor"])
        self.critic_opt.load_state_dict(s["critic"])
        self.alpha_opt.load_state_dict(s["alpha"])
        self.updates = int(s["updates"])
