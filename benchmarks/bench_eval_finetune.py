"""Fine-tuned pixel SAC updates/s: mmds' SAC (DrQ-style) vs DrQ-v2's agent update, same sizes.

The baseline is DrQ-v2's ``drqv2.py`` update written the straightforward way (its RandomShiftsAug
through ``grid_sample``, conv encoder, actor / critic trunks, clipped-noise DDPG actor, twin Q,
soft target update): one update = augment o_t and o_t+1, encode both, critic step (encoder and
critic), actor step on detached features, target update. mmds: the same on its frame replay
buffer (sampling and uint8 -> float included) with SAC's actor, entropy temperature and the conv4
encoder (one stream of 3 stacked RGB frames at 84x84: the same 4 conv layers of 32 filters),
batch and 1024-unit MLPs alike. Prints median updates/s per round, the ratio, and a profile of
where mmds' update spends its time.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval_finetune.py [--batch-size 128] [--updates 8]
    MMDS_MALLOC=default ...   # the same with glibc's default allocator thresholds
    ... --precision fp32      # mmds without bf16 autocast (auto: bf16 where the CPU has AMX / AVX-512 BF16)
    ... --device cuda         # both agents on the GPU (default cpu)
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

RGB = "observation.images.fixed"


# ---- DrQ-v2 (Yarats et al. 2021), drqv2.py, straightforwardly ----------------------------------
class RandomShiftsAug(nn.Module):
    def __init__(self, pad):
        super().__init__()
        self.pad = pad

    def forward(self, x):
        n, c, h, w = x.size()
        x = F.pad(x, (self.pad,) * 4, "replicate")
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device, dtype=x.dtype)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
        shift = torch.randint(0, 2 * self.pad + 1, size=(n, 1, 1, 2), device=x.device, dtype=x.dtype)
        shift *= 2.0 / (h + 2 * self.pad)
        return F.grid_sample(x, base_grid + shift, padding_mode="zeros", align_corners=False)


class Encoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.convnet = nn.Sequential(nn.Conv2d(c, 32, 3, stride=2), nn.ReLU(), nn.Conv2d(32, 32, 3, stride=1),
                                     nn.ReLU(), nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
                                     nn.Conv2d(32, 32, 3, stride=1), nn.ReLU())
        self.repr_dim = 32 * 35 * 35

    def forward(self, obs):
        return self.convnet(obs / 255.0 - 0.5).flatten(1)


class Actor(nn.Module):
    def __init__(self, repr_dim, action_dim, feature_dim, hidden):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.policy = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                    nn.Linear(hidden, action_dim))

    def forward(self, obs, std):
        mu = torch.tanh(self.policy(self.trunk(obs)))
        return mu, std


class Critic(nn.Module):
    def __init__(self, repr_dim, action_dim, feature_dim, hidden):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.Q1 = nn.Sequential(nn.Linear(feature_dim + action_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                nn.ReLU(), nn.Linear(hidden, 1))
        self.Q2 = nn.Sequential(nn.Linear(feature_dim + action_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, obs, action):
        h = torch.cat([self.trunk(obs), action], dim=-1)
        return self.Q1(h), self.Q2(h)


class DrQV2:
    def __init__(self, c, action_dim, hidden, lr=1e-4, feature_dim=50):
        self.encoder = Encoder(c)
        self.actor = Actor(self.encoder.repr_dim, action_dim, feature_dim, hidden)
        self.critic = Critic(self.encoder.repr_dim, action_dim, feature_dim, hidden)
        self.critic_target = Critic(self.encoder.repr_dim, action_dim, feature_dim, hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), lr=lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.aug = RandomShiftsAug(pad=4)

    def sample(self, mu, std, clip=0.3):
        eps = (torch.randn_like(mu) * std).clamp(-clip, clip)
        return (mu + eps).clamp(-1, 1)

    def update(self, obs, action, reward, discount, next_obs, std=0.2):
        obs, next_obs = self.aug(obs.float()), self.aug(next_obs.float())
        obs = self.encoder(obs)
        with torch.no_grad():
            next_obs = self.encoder(next_obs)
        with torch.no_grad():  # update_critic
            mu, _ = self.actor(next_obs, std)
            tq1, tq2 = self.critic_target(next_obs, self.sample(mu, std))
            target_q = reward + discount * torch.min(tq1, tq2)
        q1, q2 = self.critic(obs, action)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.encoder_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.encoder_opt.step()
        obs = obs.detach()  # update_actor
        mu, _ = self.actor(obs, std)
        q1, q2 = self.critic(obs, self.sample(mu, std))
        actor_loss = -torch.min(q1, q2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(), strict=True):
                tp.data.lerp_(p.data, 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--updates", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--hidden", type=int, default=1024)
    ap.add_argument("--precision", default="auto", help="mmds' SAC precision: auto, bf16 or fp32")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (both agents and their batches)")
    args = ap.parse_args()
    device = torch.device(args.device)
    cuda = device.type == "cuda"

    from mmds import encoders
    from mmds.finetune.observe import to_inputs
    from mmds.finetune.replay import FrameReplay
    from mmds.finetune.sac import SAC, SACConfig
    from mmds.perf import tune_malloc

    tuned = tune_malloc()  # both agents run in this process with the same allocator settings
    B, S, H, A = args.batch_size, 3, 84, 1
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2000, 3, H, H), dtype=np.uint8)
    replay = FrameReplay({RGB: ((3, H, H), np.uint8)}, A, capacity=2100, stack=S)
    for ep in range(10):  # 10 episodes of 199 steps from the same frames
        replay.add_first({RGB: frames[ep * 200]})
        for t in range(1, 200):
            replay.add(rng.uniform(-1, 1, A).astype(np.float32), float(rng.random()), 1.0, {RGB: frames[ep * 200 + t]})
    torch.manual_seed(0)
    ours = SAC(50, A, SACConfig(batch_size=B, hidden=args.hidden, precision=args.precision),
               encoders.build("conv4", {RGB: 3 * S}, (H, H))).to(device)
    theirs = DrQV2(3 * S, A, args.hidden)
    for m in (theirs.encoder, theirs.actor, theirs.critic, theirs.critic_target):
        m.to(device)  # in place: the optimisers keep their parameters
    gen = torch.Generator().manual_seed(0)
    x_obs = torch.from_numpy(rng.integers(0, 256, (B, 3 * S, H, H), dtype=np.uint8)).to(device)
    x_next = torch.from_numpy(rng.integers(0, 256, (B, 3 * S, H, H), dtype=np.uint8)).to(device)
    a, r, d = (torch.rand(B, A) * 2 - 1).to(device), torch.rand(B, 1).to(device), torch.ones(B, 1).to(device)

    def mmds_update():
        b = replay.sample(B, rng)
        ours.update(to_inputs({RGB: b[f"obs.{RGB}"]}, device), torch.from_numpy(b["action"]).to(device),
                    torch.from_numpy(b["reward"]).to(device), torch.from_numpy(b["discount"]).to(device),
                    to_inputs({RGB: b[f"next.{RGB}"]}, device), gen=gen)

    def drqv2_update():
        theirs.update(x_obs, a, r, d, x_next)

    def rate(fn) -> float:
        fn()  # warm-up
        if cuda:
            torch.cuda.synchronize(device)
        t = time.perf_counter()
        for _ in range(args.updates):
            fn()
        if cuda:
            torch.cuda.synchronize(device)
        return args.updates / (time.perf_counter() - t)

    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; batch {B}, 3 x RGB 84x84, conv 4 x 32, MLP {args.hidden} x 2, "
          f"malloc {'tuned (mmds.perf)' if tuned else 'default'}; mmds {'bf16 autocast' if ours.bf16 else 'fp32'}, "
          "channels-last encoder, fused Adam; DrQ-v2 fp32; device " + str(device))
    rows = []
    for k in range(args.rounds):
        m, q = rate(mmds_update), rate(drqv2_update)
        rows.append((m, q))
        print(f"round {k}: mmds {m:.2f} updates/s, DrQ-v2 {q:.2f} updates/s -> {m / q:.2f}x", flush=True)
    m, q = statistics.median(r[0] for r in rows), statistics.median(r[1] for r in rows)
    print(f"median: mmds {m:.2f} updates/s, DrQ-v2 {q:.2f}: {m / q:.2f}x "
          f"(paired {statistics.median(a / b for a, b in rows):.2f}x; goal >= 1.5x)")
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        for _ in range(3):
            mmds_update()
        if cuda:
            torch.cuda.synchronize(device)
    key = "self_device_time_total" if cuda else "self_cpu_time_total"
    print(f"where mmds' update spends its time (3 updates, {'self device' if cuda else 'self CPU'}):")
    print(prof.key_averages().table(sort_by=key, row_limit=12, max_name_column_width=40))


if __name__ == "__main__":
    main()
