"""Soft actor-critic (Haarnoja et al. 2018) on encoder features, DrQ-style for pixels.

Actor and critic each start with a trunk ``Linear(F, 50) -> LayerNorm -> tanh`` (DrQ-v2), so any
encoder's features (conv4 50-d per stream, sagan 512-d, state) enter at the same scale
(``trunk_dim=0``: none, the MLPs read the features themselves, as DDM's 3 FC layers on its code).
Double Q with target networks, tanh-squashed Gaussian policy, automatic entropy temperature
(target entropy -|A|). ``encoder`` is ``None`` when features are given (frozen encoders, state,
blind: features are cached in the replay buffer), or the module fine-tuned DrQ-style: random shift
(pad 4) on o_t and o_t+1, the critic's gradient trains it, the actor sees detached features. By
default, as in DrQ-v2, the target critic reads the online encoder's features of o_t+1 (one encoder
pass fewer per update); ``target_encoder=True`` gives the target critic its own EMA copy of the
encoder (DrQ's and DDM's releases, SAC-AE; rate ``encoder_tau``). Defaults: DrQ (Kostrikov et al.
2020); ``--protocol`` (mmds.protocols) sets each paper's values.

With ``weight`` (prioritised replay) the critic's squared errors are importance-weighted and
``update`` returns |TD error| per sample for the new priorities.

Speed (``benchmarks/bench_eval_*.py``): with ``precision="auto"`` on hardware with native bf16
(CUDA, or CPUs with AMX / AVX-512 BF16) the encoder and the MLPs' hidden layers run under bf16
autocast while every output layer, loss, target and optimiser state stays float32 (one update's
losses agree with float32 within 1%, tested); the fine-tuned encoder runs channels-last; Adam is
the fused kernel; the target update is one fused lerp.

Losses (DrQ Eq. 2-3: K augmentations ν'_k of o_t+1 for the target, M augmentations ν_m of o_t):
  y        = 1/K Σ_k [r + γ d (min_j Q'_j(h'(o_t+1, ν'_k), a'_k) - α log π(a'_k | h(o_t+1, ν'_k)))],
             a'_k ~ π(h(o_t+1, ν'_k))
  L_critic = 1/M Σ_m Σ_j (Q_j(h(o_t, ν_m), a_t) - y)^2        (x the PER weight w_i per sample)
  L_actor  = α log π(a | sg(h_t)) - min_j Q_j(sg(h_t), a),   a ~ π(sg(h_t)),  h_t = h(o_t, ν_1)
  L_alpha  = -α (log π(a | sg(h_t)) + H_target)
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmds.pretrain.augment import random_shift


@dataclass
class SACConfig:
    lr: float = 1e-3
    batch_size: int = 512
    hidden: int = 1024
    trunk_dim: int = 50  # Linear -> LayerNorm -> tanh before each MLP; 0: none (the MLPs read the features)
    discount: float = 0.99
    init_temperature: float = 0.1
    critic_tau: float = 0.01
    actor_update_every: int = 2
    target_update_every: int = 2
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    shift_pad: int = 4
    augment_k: int = 1  # DrQ's K: augmentations of o_t+1 averaged in the target (DrQ: 2)
    augment_m: int = 1  # DrQ's M: augmentations of o_t in the critic loss (DrQ: 2)
    target_encoder: bool = False  # the target critic has its own EMA copy of a fine-tuned encoder
    encoder_tau: float = 0.0  # its EMA rate; 0: critic_tau
    alpha_beta1: float = 0.5  # Adam β1 of the temperature (SAC-AE's 0.5; DrQ's release: 0.9)
    replay_size: int = 100_000
    replay: str = "uniform"  # uniform or prioritized (PER, Schaul et al. 2016: proportional)
    per_alpha: float = 0.6  # PER's priority exponent α
    per_beta: float = 0.4  # PER's importance-weight exponent β0, annealed linearly to 1 over the run
    seed_steps: int = 1000  # agent steps of uniform random actions before learning
    grad_clip: float = 0.0  # max gradient norm of actor and critic (+ encoder); 0: off (GoT-SAC: 1.0)
    precision: str = "auto"  # auto (bf16 autocast where the hardware has it natively), bf16 or fp32


PRECISIONS = ("auto", "bf16", "fp32")


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` multiplies bf16 natively (CUDA with bf16; CPUs with AMX or AVX-512 BF16)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return dev.type == "cpu" and (torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def resolve_precision(precision: str, device) -> bool:
    """``--option precision=`` -> whether to autocast to bf16."""
    if precision not in PRECISIONS:
        from mmds.errors import choose

        raise choose("precision", precision, PRECISIONS)
    return precision == "bf16" or (precision == "auto" and native_bf16(device))


def _trunk(feature_dim: int, out: int) -> nn.Module:
    """``Linear -> LayerNorm -> tanh`` to ``out``; ``out`` 0: the identity (the features as they are)."""
    if out <= 0:
        return nn.Identity()
    return nn.Sequential(nn.Linear(feature_dim, out), nn.LayerNorm(out), nn.Tanh())


BF16_MIN_BATCH = 32  # acting (batch 1) stays float32: bf16 only pays off on training batches


class MLP(nn.Sequential):
    """Linear-ReLU-Linear-ReLU-Linear; with ``bf16`` the hidden layers of training batches run under
    bf16 autocast and the output layer in float32 (the values TD targets and losses are made of)."""

    def __init__(self, i: int, hidden: int, o: int):
        super().__init__(nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, o))
        self.bf16 = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bf16 and len(x) >= BF16_MIN_BATCH):
            h = self[3](self[2](self[1](self[0](x))))
        return self[4](h.float())


def _mlp(i: int, hidden: int, o: int) -> MLP:
    return MLP(i, hidden, o)


def adam(params, lr: float, **kw) -> torch.optim.Adam:
    """Adam, the fused kernel where this torch has it for the parameters' device."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True, **kw)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, **kw)


class Actor(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, cfg: SACConfig):
        super().__init__()
        dim = cfg.trunk_dim if cfg.trunk_dim > 0 else feature_dim
        self.trunk, self.pi = _trunk(feature_dim, cfg.trunk_dim), _mlp(dim, cfg.hidden, 2 * action_dim)
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def forward(self, h: torch.Tensor, deterministic: bool = False, gen: torch.Generator | None = None):
        """(action in [-1, 1], log π(action)); deterministic: tanh(mean), log π None."""
        mu, log_std = self.pi(self.trunk(h)).chunk(2, dim=-1)
        if deterministic:
            return torch.tanh(mu), None
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        # the loops' generator lives on the CPU: draw there, then move (CUDA refuses a CPU generator)
        eps = torch.randn(mu.shape, generator=gen).to(mu.device) if gen is not None else torch.randn_like(mu)
        u = mu + std * eps
        a = torch.tanh(u)
        # log N(u; mu, std) - log |d tanh(u) / du|, summed over action dims
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp


class Critic(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, cfg: SACConfig):
        super().__init__()
        dim = cfg.trunk_dim if cfg.trunk_dim > 0 else feature_dim
        self.trunk = _trunk(feature_dim, cfg.trunk_dim)
        self.q1 = _mlp(dim + action_dim, cfg.hidden, 1)
        self.q2 = _mlp(dim + action_dim, cfg.hidden, 1)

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
        self.set_precision(resolve_precision(cfg.precision, "cpu"))  # .to(device) resolves it again there
        # conv trunks run channels-last (1.2x faster convolutions on CPU, measured); a transformer's patch
        # embedding does not gain from it (GoT: 1.25x slower, measured), it says so with channels_last = False
        self.channels_last = encoder is not None and getattr(encoder, "channels_last", True)
        if self.channels_last:
            encoder.to(memory_format=torch.channels_last)
        # DrQ's / DDM's releases: the target critic has its own encoder, an EMA copy (made after the layout change)
        self.encoder_target = None
        if encoder is not None and cfg.target_encoder:
            self.encoder_target = copy.deepcopy(encoder).requires_grad_(False)
        critic_params = list(self.critic.parameters()) + (list(encoder.parameters()) if encoder is not None else [])
        self.actor_opt = adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = adam(critic_params, lr=cfg.lr)
        self.critic_params = critic_params
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, betas=(cfg.alpha_beta1, 0.999))
        self.updates = 0

    def to(self, *args, **kwargs):
        """Move, then turn bf16 autocast on where the device has it natively (``precision``)."""
        out = super().to(*args, **kwargs)
        self.set_precision(resolve_precision(self.cfg.precision, self.log_alpha.device))
        return out

    def set_precision(self, bf16: bool) -> None:
        self.bf16 = bf16
        for m in self.modules():
            if isinstance(m, MLP):
                m.bf16 = bf16

    def features(self, obs, encoder: nn.Module | None = None) -> torch.Tensor:
        """The encoder's (or ``encoder``'s: the target copy) features of ``obs``; ``obs`` itself without one."""
        if self.encoder is None:
            return obs
        encoder = encoder if encoder is not None else self.encoder
        bf16 = self.bf16 and len(next(iter(obs.values()))) >= BF16_MIN_BATCH
        dtype = torch.bfloat16 if bf16 else torch.float32  # one pass: cast and channels-last together
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        obs = {k: v.to(dtype, memory_format=fmt) if v.dim() == 4 else v for k, v in obs.items()}
        with torch.autocast(self.log_alpha.device.type, dtype=torch.bfloat16, enabled=bf16):
            return encoder(obs).float()

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, gen: torch.Generator | None = None) -> torch.Tensor:
        return self.actor(self.features(obs), deterministic, gen)[0]

    def _augmented(self, obs, n: int, gen):
        """``n`` independent DrQ random shifts of ``obs``, concatenated along the batch ((n B, ...));
        ``obs`` itself without augmentation (features, or ``shift_pad`` 0)."""
        if self.encoder is None or self.cfg.shift_pad <= 0:
            return obs
        views = [random_shift(obs, self.cfg.shift_pad, gen) for _ in range(n)]
        return views[0] if n == 1 else {k: torch.cat([v[k] for v in views]) for k in obs}

    def update(self, obs, action, reward, discount, next_obs, gen: torch.Generator | None = None,
               weight: torch.Tensor | None = None) -> dict:
        """One SAC update on a batch of B transitions; ``weight`` (B,): importance weights of a prioritised
        replay (the returned ``td_abs`` (B,) array is then the new priorities' |TD error|)."""
        cfg = self.cfg
        augments = self.encoder is not None and cfg.shift_pad > 0
        K, M = (cfg.augment_k, cfg.augment_m) if augments else (1, 1)
        B = len(action)
        # DrQ: independent random shifts of o_t (M views) and o_t+1 (K views), drawn in that order
        obs, next_obs = self._augmented(obs, M, gen), self._augmented(next_obs, K, gen)
        alpha = self.log_alpha.exp().detach()
        h = self.features(obs)  # (M B, F)
        with torch.no_grad():
            h_next = self.features(next_obs)  # (K B, F): the actor's input
            h_next_t = h_next if self.encoder_target is None else self.features(next_obs, self.encoder_target)
            a_next, logp_next = self.actor(h_next, gen=gen)
            q1_t, q2_t = self.critic_target(h_next_t, a_next)
            v_next = (torch.min(q1_t, q2_t) - alpha * logp_next).view(K, B).mean(0)  # DrQ Eq. 2: 1/K Σ_k
            y = reward + cfg.discount * discount * v_next
        q1, q2 = self.critic(h, action.repeat(M, 1))
        y_m = y.repeat(M)
        if weight is None:  # DrQ Eq. 3: 1/(M B) Σ (Q - y)^2 for each Q
            critic_loss = F.mse_loss(q1, y_m) + F.mse_loss(q2, y_m)
        else:  # PER: each sample's squared error times its importance weight
            w = weight.repeat(M)
            critic_loss = (w * ((q1 - y_m).pow(2) + (q2 - y_m).pow(2))).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.critic_params, cfg.grad_clip)
        self.critic_opt.step()
        m = {"critic_loss": critic_loss.item(), "q": q1.mean().item()}
        if weight is not None:  # new priorities: |TD| of the first view, the larger of the two Q's errors
            td = torch.max((q1[:B] - y).abs(), (q2[:B] - y).abs())
            m["td_abs"] = td.detach().float().cpu().numpy()
        if self.updates % cfg.actor_update_every == 0:
            hd = h[:B].detach()  # the actor never trains the encoder; it reads the first view (DrQ's release)
            a, logp = self.actor(hd, gen=gen)
            q1_pi, q2_pi = self.critic(hd, a)
            actor_loss = (alpha * logp - torch.min(q1_pi, q2_pi)).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
            self.actor_opt.step()
            alpha_loss = -(self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            m |= {"actor_loss": actor_loss.item(), "alpha": alpha.item(), "entropy": -logp.mean().item()}
        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():  # critic_target <- (1 - tau) critic_target + tau critic, one fused call
                torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()),
                                     cfg.critic_tau)
                if self.encoder_target is not None:
                    torch._foreach_lerp_(list(self.encoder_target.parameters()), list(self.encoder.parameters()),
                                         cfg.encoder_tau or cfg.critic_tau)
        self.updates += 1
        return m

    def optim_state(self) -> dict:
        return {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict(),
                "alpha": self.alpha_opt.state_dict(), "updates": self.updates, "bf16": self.bf16}

    def load_optim_state(self, s: dict) -> None:
        """Restore the optimisers (and the precision the run trained with, so a resumed run on other
        hardware keeps it)."""
        for opt, key in ((self.actor_opt, "actor"), (self.critic_opt, "critic"), (self.alpha_opt, "alpha")):
            opt.load_state_dict(s[key])
            for p, st in opt.state.items():  # the fused kernel walks memory: moments in the weights' layout
                for k, v in st.items():
                    if torch.is_tensor(v) and v.shape == p.shape and v.stride() != p.stride():
                        st[k] = torch.empty_like(p).copy_(v)
        self.updates = int(s["updates"])
        self.set_precision(bool(s.get("bf16", self.bf16)))
