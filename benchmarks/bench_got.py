"""GoT-SAC updates per second (batch 128, 128 x 160 RGB-D, early fusion), side by side in one run.

(a) plain: the same network written plainly — patches cut with reshape / permute and projected by an
    ``nn.Linear``, pre-norm blocks of ``nn.MultiheadAttention`` called as ``attn(x, x, x)`` (its
    default ``need_weights=True``: the attention matrix is materialised and averaged over heads) and a
    GELU MLP — same widths, same parameter count;
(b) mmds: :class:`mmds.encoders.got.GoTEncoder` (patch embedding as one strided convolution, PyTorch's
    ``nn.TransformerEncoder``: fused QKV projection, scaled-dot-product attention), and on hardware with
    native bf16 (CUDA, AMX / AVX-512 BF16 CPUs) its SAC update under bf16 autocast (``precision=auto``).

Both run the full SAC update (critic through the encoder, actor, temperature, target EMA) from the same
weights. Rounds are interleaved and medians reported. Goal: (b)/(a) >= 1.3.

    .venv/bin/python benchmarks/bench_got.py [--batch 128] [--rounds 5] [--updates 3] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import torch
from torch import nn

from mmds import encoders
from mmds.encoders.got import GOAL, GOAL_SCALE
from mmds.finetune.sac import SAC, SACConfig

RGB, DEPTH = "observation.images.head", "observation.images.head_depth"


class PlainBlock(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        y = self.ln1(h)
        a, _ = self.attn(y, y, y)
        h = h + a
        return h + self.mlp(self.ln2(h))


class PlainGoT(nn.Module):
    """The GoT of Depth Matters written plainly (see the module docstring)."""

    def __init__(self, channels: int, width: int = 256, blocks: int = 2, heads: int = 4, patch=(16, 20), n: int = 64):
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(channels * patch[0] * patch[1], width)
        self.goal = nn.Sequential(nn.Linear(2, width), nn.GELU(), nn.Linear(width, width))
        self.pos = nn.Parameter(torch.zeros(1, n + 1, width))
        self.blocks = nn.ModuleList(PlainBlock(width, heads) for _ in range(blocks))
        self.norm = nn.LayerNorm(width)
        self.register_buffer("scale", torch.tensor(GOAL_SCALE))
        self.feature_dim = width
        self.channels_last = False  # as mmds' GoT: no channels-last inputs in SAC

    def forward(self, obs):
        rgb = obs[RGB] + 0.05 * torch.randn_like(obs[RGB]) if self.training else obs[RGB]  # the same RGB noise
        x = torch.cat([rgb, obs[DEPTH]], 1)
        B, C, H, W = x.shape
        ph, pw = self.patch
        p = x.reshape(B, C, H // ph, ph, W // pw, pw).permute(0, 2, 4, 1, 3, 5).reshape(B, -1, C * ph * pw)
        h = torch.cat([self.goal(obs[GOAL] * self.scale).unsqueeze(1), self.proj(p)], 1) + self.pos
        for b in self.blocks:
            h = b(h)
        return self.norm(h[:, 0])


def batch(b: int, device):
    g = torch.Generator().manual_seed(0)

    def obs():
        rgb, depth = torch.rand(b, 3, 128, 160, generator=g), torch.rand(b, 1, 128, 160, generator=g)
        return {RGB: rgb.to(device), DEPTH: depth.to(device), GOAL: torch.rand(b, 2, generator=g).to(device)}

    return (obs(), (torch.rand(b, 2, generator=g) * 2 - 1).to(device), torch.rand(b, generator=g).to(device),
            torch.ones(b, device=device), obs())


def agent(enc, precision: str, device):
    cfg = SACConfig(batch_size=128, hidden=256, shift_pad=0, grad_clip=1.0, actor_update_every=1,
                    target_update_every=1, precision=precision)
    return SAC(enc.feature_dim, 2, cfg, enc).to(device)


def ups(a, data, n: int, device) -> float:
    gen = torch.Generator().manual_seed(0)
    a.update(*data, gen=gen)  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(n):
        a.update(*data, gen=gen)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    ours = encoders.build("got", {RGB: 3, DEPTH: 1}, (128, 160))
    plain = PlainGoT(4)
    assert sum(p.numel() for p in ours.parameters()) == sum(p.numel() for p in plain.parameters())
    agents = {"a_plain_mha": agent(plain, "fp32", device), "b_mmds_fp32": agent(ours, "fp32", device)}
    from mmds.finetune.sac import native_bf16

    if native_bf16(device):
        agents["b_mmds_auto_bf16"] = agent(encoders.build("got", {RGB: 3, DEPTH: 1}, (128, 160)), "auto", device)
    data = batch(args.batch, device)
    samples = {k: [] for k in agents}
    for _ in range(args.rounds):
        for k, a in agents.items():
            samples[k].append(ups(a, data, args.updates, device))
    med = {k: statistics.median(v) for k, v in samples.items()}
    best = max(v for k, v in med.items() if k.startswith("b_"))
    print(f"GoT-SAC update, batch {args.batch}, 128x160 RGB-D early fusion, median of {args.rounds} rounds x "
          f"{args.updates} updates on {device} ({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads)")
    for k, v in med.items():
        print(f"  {k:18s}: {v:8.3f} updates/s")
    print(f"  fp32 ratio (b)/(a) = {med['b_mmds_fp32'] / med['a_plain_mha']:.2f}; best mmds / plain = "
          f"{best / med['a_plain_mha']:.2f}  (goal >= 1.3)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"device": str(device), "median_updates_per_s": med, "samples": samples}, fh, indent=2)


if __name__ == "__main__":
    main()
