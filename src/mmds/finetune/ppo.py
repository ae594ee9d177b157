"""Proximal policy optimisation (Schulman et al. 2017), clipped, with GAE, on encoder features.

A2C's downstream algorithm. Gaussian policy (state-independent log std) — or, for a discrete action
space (nav ``actions=discrete``: forward / left / right, A2C's RoboTHOR protocol), a categorical
policy over ``discrete`` logits, actions stored as their index — and value function, each
with a ``Linear(F, 50) -> LayerNorm -> tanh`` trunk (as in :mod:`mmds.finetune.sac`). Rollouts of
``rollout_steps`` from ``num_envs`` environments; actions clipped to [-1, 1] in the environment,
log-probabilities of the unclipped sample. With an ``encoder`` (finetune), the value loss trains it
and the policy sees detached features (the same rule as SAC: the actor never trains the encoder).

  δ_t = r_t + γ d_t V(h_t+1) - V(h_t);   Â_t = Σ_l (γλ)^l δ_t+l  (GAE, reset at episode ends)
  ratio = π(a | h) / π_old(a | h)
  L = -E[min(ratio Â, clip(ratio, 1 ± ε) Â)] + c_v E[(V(h) - R̂)^2] - c_e E[H(π)]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass
class PPOConfig:
    lr: float = 3e-4
    num_envs: int = 4
    rollout_steps: int = 256  # per environment
    epochs: int = 10
    minibatch_size: int = 256
    discount: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: int = 256
    trunk_dim: int = 50
    init_log_std: float = -0.5
    normalize_reward: bool = True  # divide rewards by the running std of discounted returns


def _head(feature_dim: int, cfg: PPOConfig, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(feature_dim, cfg.trunk_dim), nn.LayerNorm(cfg.trunk_dim), nn.Tanh(),
                         nn.Linear(cfg.trunk_dim, cfg.hidden), nn.Tanh(), nn.Linear(cfg.hidden, cfg.hidden), nn.Tanh(),
                         nn.Linear(cfg.hidden, out))


class RewardScaler(nn.Module):
    """Rewards divided by the running std of the discounted return (as gym's ``NormalizeReward``),
    so value targets stay near 1 whatever the task's reward scale. Its statistics are buffers
    (checkpointed with the agent)."""

    def __init__(self, num_envs: int, gamma: float):
        super().__init__()
        self.gamma = gamma
        self.register_buffer("ret", torch.zeros(num_envs, dtype=torch.float64))
        self.register_buffer("stats", torch.tensor([0.0, 0.0, 1e-4], dtype=torch.float64))  # mean, M2, count

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        r = torch.from_numpy(reward.astype(np.float64))
        self.ret.mul_(self.gamma).add_(r)
        mean, m2, n = self.stats.tolist()
        for x in self.ret.tolist():  # Welford
            n += 1
            d = x - mean
            mean += d / n
            m2 += d * (x - mean)
        self.stats.copy_(torch.tensor([mean, m2, n], dtype=torch.float64))
        self.ret.mul_(torch.from_numpy(1.0 - done.astype(np.float64)))
        return (reward / np.sqrt(m2 / n + 1e-8)).astype(np.float32)


class PPO(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, cfg: PPOConfig, encoder: nn.Module | None = None,
                 discrete: int = 0):
        super().__init__()
        self.cfg, self.encoder, self.discrete = cfg, encoder, int(discrete)
        self.pi, self.v = _head(feature_dim, cfg, self.discrete or action_dim), _head(feature_dim, cfg, 1)
        nn.init.orthogonal_(self.pi[-1].weight, 0.01)
        nn.init.zeros_(self.pi[-1].bias)
        self.log_std = nn.Parameter(torch.full((action_dim,), cfg.init_log_std))
        self.scaler = RewardScaler(cfg.num_envs, cfg.discount) if cfg.normalize_reward else None
        self.value_params = [*self.v.parameters(), *(encoder.parameters() if encoder is not None else [])]
        self.opt = torch.optim.Adam(self.parameters(), lr=cfg.lr, eps=1e-5)
        self.updates = 0

    def features(self, obs) -> torch.Tensor:
        return obs if self.encoder is None else self.encoder(obs)

    def dist(self, h: torch.Tensor) -> torch.distributions.Distribution:
        if self.discrete:
            return torch.distributions.Categorical(logits=self.pi(h))
        return torch.distributions.Normal(self.pi(h), self.log_std.exp().expand(h.shape[0], -1))

    def log_prob(self, d: torch.distributions.Distribution, a: torch.Tensor) -> torch.Tensor:
        """log π(a) (B,): summed over action dims, or of the index (a (B, 1)) for a categorical policy."""
        return d.log_prob(a[:, 0].long()) if self.discrete else d.log_prob(a).sum(-1)

    def entropy(self, d: torch.distributions.Distribution) -> torch.Tensor:
        return d.entropy() if self.discrete else d.entropy().sum(-1)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, gen: torch.Generator | None = None):
        """(action (B, A) unclipped — (B, 1) indices for a categorical policy —, log π (B,), value (B,))."""
        h = self.features(obs)
        d = self.dist(h)
        if self.discrete:
            if deterministic:
                a = d.probs.argmax(-1, keepdim=True).float()
            else:
                a = torch.multinomial(d.probs, 1, generator=gen).float()
        else:
            a = d.mean if deterministic else d.mean + d.stddev * torch.randn(d.mean.shape, generator=gen)
        return a, self.log_prob(d, a), self.v(h).squeeze(-1)

    @torch.no_grad()
    def value(self, obs) -> torch.Tensor:
        return self.v(self.features(obs)).squeeze(-1)

    @staticmethod
    def gae(reward: np.ndarray, discount: np.ndarray, value: np.ndarray, next_value: np.ndarray, done: np.ndarray,
            gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """(advantages, returns), each (T, N). ``discount`` 0 at terminal states (no bootstrap);
        ``done`` 1 where an episode ended (terminal or time limit: the trace is cut there);
        ``next_value`` (T, N): V of the observation after each step (the final observation at ends)."""
        T = len(reward)
        adv = np.zeros_like(reward)
        last = np.zeros(reward.shape[1], np.float32)
        for t in reversed(range(T)):
            delta = reward[t] + gamma * discount[t] * next_value[t] - value[t]
            last = delta + gamma * lam * (1.0 - done[t]) * last
            adv[t] = last
        return adv, adv + value

    def update(self, obs, action, logp_old, advantages, returns, rng: np.random.Generator) -> dict:
        """Clipped PPO epochs over one rollout (obs: features (M, F) or {feature: (M, C, H, W)})."""
        cfg = self.cfg
        M = len(action)
        adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        stats = []
        for _ in range(cfg.epochs):
            perm = torch.from_numpy(rng.permutation(M))
            for lo in range(0, M, cfg.minibatch_size):
                i = perm[lo:lo + cfg.minibatch_size]
                ob = obs[i] if isinstance(obs, torch.Tensor) else {k: v[i] for k, v in obs.items()}
                h = self.features(ob)
                d = self.dist(h.detach())  # the policy never trains the encoder
                logp = self.log_prob(d, action[i])
                ratio = (logp - logp_old[i]).exp()
                pg = -torch.min(ratio * adv[i], ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv[i]).mean()
                v_loss = (self.v(h).squeeze(-1) - returns[i]).pow(2).mean()
                ent = self.entropy(d).mean()
                loss = pg + cfg.value_coef * v_loss - cfg.entropy_coef * ent
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                # clipped apart: the value loss (returns of hundreds) would otherwise dwarf the policy's gradient
                nn.utils.clip_grad_norm_([*self.pi.parameters(), self.log_std], cfg.max_grad_norm)
                nn.utils.clip_grad_norm_(self.value_params, cfg.max_grad_norm)
                self.opt.step()
                clipped = ((ratio - 1).abs() > cfg.clip).float().mean()
                stats.append((pg.item(), v_loss.item(), ent.item(), clipped.item()))
        self.updates += 1
        s = np.mean(stats, 0)
        return {"policy_loss": float(s[0]), "value_loss": float(s[1]), "entropy": float(s[2]),
                "clip_fraction": float(s[3])}

    def optim_state(self) -> dict:
        return {"opt": self.opt.state_dict(), "updates": self.updates}

    def load_optim_state(self, s: dict) -> None:
        self.opt.load_state_dict(s["opt"])
        self.updates = int(s["updates"])
