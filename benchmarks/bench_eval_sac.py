"""Agent steps/s of frozen-encoder SAC: `mmds eval` vs stable-baselines3 SAC with the same encoder.

Both train SAC online on cartpole-swingup from 84x84 RGB + depth, 3-frame stacks, through the same
frozen conv4 encoder (exported once, random weights: the speed does not depend on them), with the
same sizes (batch, 1024-unit MLPs, one update per agent step, action repeat 8). A step is env +
render + encode + update. mmds encodes each observation once and keeps the features in its replay
buffer; SB3 gets the encoder as its ``features_extractor`` (shared by actor and critic), stores the
stacked images and re-encodes every sampled batch. Timed after the random-action warm-up
(``--warmup`` steps) for ``--steps`` learning steps per round; medians over rounds, interleaved.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval_sac.py [--steps 125] [--sb3-steps 40] [--batch-size 128]
        [--precision auto|bf16|fp32]   # mmds' SAC precision (auto: bf16 where the CPU has AMX / AVX-512 BF16)
        [--device cpu|cuda]            # both agents' device (default cpu)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
RGB, DEPTH = "observation.images.fixed", "observation.images.fixed_depth"


def export_encoder(path: Path, size: int):
    import torch

    from mmds import encoders
    from mmds.envs.dmc import DMCMultiModalEnv

    clip = DMCMultiModalEnv("dmc:cartpole-swingup", modalities=("state",)).depth_max
    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 9, DEPTH: 3}, (size, size))
    encoders.export(enc, path, method="random", frame_stack=3,
                    normalisation={RGB: {"kind": "rgb", "scale": 1 / 255}, DEPTH: {"kind": "depth", "clip": clip}})
    return path


def run_mmds(encoder: Path, out: Path, warmup: int, steps: int, batch: int, precision: str = "auto",
             device: str = "cpu") -> float:
    """Agent steps/s over the training episodes after the warm-up (each cartpole episode: 125 steps)."""
    from mmds.finetune import EvalConfig, evaluate

    frames = (warmup + steps) * 8
    evaluate(EvalConfig(encoder=str(encoder), env="dmc:cartpole-swingup", frames=frames, seeds=1,
                        eval_every=10**9, eval_episodes=1, out=str(out), device=device,
                        options={"batch_size": batch, "seed_steps": warmup, "precision": precision}))
    rows = [json.loads(x) for x in (out / "seed_0" / "train.jsonl").read_text().splitlines()]
    learning = [r for r in rows if r["frame"] > warmup * 8]
    return statistics.median(r["fps"] / 8 for r in learning)


def run_sb3(encoder: Path, warmup: int, steps: int, batch: int, device: str = "cpu") -> float:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    from mmds import encoders
    from mmds.finetune.observe import ObservationPipe, resolve

    source = resolve(str(encoder), (), (), 84, 3, 1.0, 0)

    class Stacked(gym.Env):
        """The same env and frame stacks as mmds, as a gymnasium Dict of (S*C, H, W) arrays."""

        def __init__(self):
            from mmds.envs.dmc import DMCMultiModalEnv

            self.env = DMCMultiModalEnv("dmc:cartpole-swingup", modalities=("rgb", "depth", "state"), size=84)
            self.pipe = ObservationPipe(source)
            self.action_space = self.env.action_space
            self.observation_space = gym.spaces.Dict({
                RGB: gym.spaces.Box(0, 255, (9, 84, 84), np.uint8),
                DEPTH: gym.spaces.Box(0.0, 1.0, (3, 84, 84), np.float32)})

        def _obs(self):
            cur = self.pipe.current()
            return {RGB: cur[RGB].reshape(9, 84, 84), DEPTH: cur[DEPTH].reshape(3, 84, 84).astype(np.float32)}

        def reset(self, *, seed=None, options=None):
            obs, info = self.env.reset(seed=seed)
            self.pipe.reset(obs)
            return self._obs(), {}

        def step(self, action):
            obs, r, term, trunc, info = self.env.step(action)
            self.pipe.push(obs)
            return self._obs(), r, term, trunc, {}

    class Frozen(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            enc = encoders.load(encoder)
            super().__init__(observation_space, enc.feature_dim)
            self.enc = enc.requires_grad_(False)

        def forward(self, obs):
            with torch.no_grad():
                return self.enc({RGB: obs[RGB].float() / 255.0, DEPTH: obs[DEPTH].float()})

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t = None

        def _on_step(self) -> bool:
            if self.num_timesteps == warmup:
                self.t = time.perf_counter()
            return True

    model = SAC("MultiInputPolicy", Stacked(), batch_size=batch, learning_starts=warmup, buffer_size=warmup + steps + 8,
                learning_rate=1e-3, tau=0.01, gamma=0.99, ent_coef="auto_0.1", train_freq=1, gradient_steps=1,
                policy_kwargs={"features_extractor_class": Frozen, "share_features_extractor": True,
                               "net_arch": [1024, 1024]}, device=device, seed=0)
    clock = Clock()
    model.learn(total_timesteps=warmup + steps, callback=clock)
    return steps / (time.perf_counter() - clock.t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=int, default=125)
    ap.add_argument("--steps", type=int, default=250, help="mmds learning steps per round (2 episodes)")
    ap.add_argument("--sb3-steps", type=int, default=40, help="SB3 learning steps per round (it is slow)")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--precision", default="auto", help="mmds' SAC precision: auto, bf16 or fp32")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (both agents)")
    args = ap.parse_args()

    import torch

    from mmds.finetune.sac import native_bf16

    tmp = Path(tempfile.mkdtemp(prefix="bench_eval_sac_"))
    try:
        enc = export_encoder(tmp / "encoder", 84)
        print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
              f"{torch.get_num_threads()} threads; cartpole-swingup RGB + depth 84x84, 3-frame stacks, frozen conv4, "
              f"batch {args.batch_size}, MLP 1024x2; mmds precision {args.precision} "
              f"(bf16 native here: {native_bf16(args.device)}), SB3 fp32; device {args.device}")
        ours, theirs, ratios = [], [], []
        for r in range(args.rounds):
            a = run_mmds(enc, tmp / f"mmds{r}", args.warmup, args.steps, args.batch_size, args.precision, args.device)
            b = run_sb3(enc, args.warmup, args.sb3_steps, args.batch_size, args.device)
            ours.append(a)
            theirs.append(b)
            ratios.append(a / b)
            print(f"round {r}: mmds {a:.2f} agent steps/s, stable-baselines3 {b:.2f} -> {a / b:.2f}x", flush=True)
        print(f"median: mmds {statistics.median(ours):.2f} steps/s, stable-baselines3 {statistics.median(theirs):.2f} "
              f"steps/s: {statistics.median(ours) / statistics.median(theirs):.2f}x "
              f"(paired {statistics.median(ratios):.2f}x; goal >= 20x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
