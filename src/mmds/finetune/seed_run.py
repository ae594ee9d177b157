"""One seed of ``mmds eval``: its environments, observation features, agent, logs and checkpoints
(:class:`SeedRun`, shared by the SAC and PPO loops)."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mmds.checkpoint import load_checkpoint, save_checkpoint
from mmds.device import resolve_device
from mmds.envs.families import Metric, registered_families
from mmds.finetune.config import EVAL_SEED_OFFSET, EvalConfig, agent_config
from mmds.finetune.lockstep import BatchPipes, inference_encoder, lockstep_episodes
from mmds.finetune.observe import (
    BLIND_DIM,
    GOAL,
    SCRATCH_MODALITIES,
    ObservationPipe,
    Source,
    blind_features,
    resolve,
    to_inputs,
)
from mmds.finetune.records import count_lines, plot_curves, read_jsonl, truncate_lines, write_csv


class Features:
    """How observations become what the agent and the replay buffer hold."""

    def __init__(self, source: Source, finetune: bool, device):
        self.source, self.finetune, self.device = source, finetune, device
        self.pipe = ObservationPipe(source)
        enc = source.encoder
        if enc is not None:
            enc.to(device)
            if not finetune:  # frozen: its inference copy (spectral norm folded); exports keep the source's
                enc = inference_encoder(enc.eval().requires_grad_(False))
        self.encoder = enc

    @property
    def keys(self) -> list[str]:
        """The encoder inputs a stored frame holds (image streams, and the goal on nav tasks)."""
        return [*self.source.streams, *([GOAL] if self.source.goal else [])]

    @property
    def dim(self) -> int:
        if self.source.kind == "blind":
            return BLIND_DIM  # on every task: nav's goal fills the first two (observe)
        return int(self.encoder.feature_dim) if self.encoder is not None else -1

    def columns(self, state_dim: int) -> tuple[dict, int]:
        """Replay columns and frame stack."""
        if self.finetune:
            cols = {}
            for f, c in self.source.streams.items():
                dt = np.uint8 if self.source.normalisation[f]["kind"] == "rgb" else np.float16
                cols[f] = ((c, *self.source.hw), dt)
            if self.source.goal:
                cols[GOAL] = ((2,), np.float32)
            return cols, self.source.frame_stack
        dim = state_dim if self.source.kind == "state" else self.dim
        return {"h": ((dim,), np.float32)}, 1

    def observe(self, obs: dict, first: bool) -> dict[str, np.ndarray]:
        """Advance the frame stack with ``obs``; the row the replay buffer stores for it."""
        kind = self.source.kind
        if kind == "state":
            return {"h": np.asarray(obs["state"], np.float32)}
        if kind == "blind":  # no pixels; on a task with a goal (nav) the scaled goal, zeros after it
            return {"h": blind_features(obs)}
        fr = self.pipe.reset(obs) if first else self.pipe.push(obs)
        if self.finetune:
            return fr
        with torch.no_grad():
            h = self.encoder(to_inputs({k: v[None] for k, v in self.pipe.current().items()}, self.device))
        return {"h": h[0].float().cpu().numpy()}

    def agent_input(self, row: dict[str, np.ndarray]):
        """The current observation as the agent's input (batch of 1)."""
        if self.finetune:
            return to_inputs({k: v[None] for k, v in self.pipe.current().items()}, self.device)
        return torch.from_numpy(row["h"][None]).to(self.device)

    def batch_input(self, batch: dict, prefix: str):
        if self.finetune:
            return to_inputs({f: batch[f"{prefix}.{f}"] for f in self.keys}, self.device)
        return torch.from_numpy(batch[f"{prefix}.h"]).to(self.device)


def make_eval_env(cfg: EvalConfig, source: Source, condition: str, seed: int):
    """The environment of ``source``'s streams; an exported encoder's voxel grids (bins, ``t0``) as it was
    trained on them (an explicit ``--event-t0`` that differs: a one-line error)."""
    from mmds.envs import make_env
    from mmds.errors import MmdsError

    mods = tuple(dict.fromkeys((*source.modalities, "state")))
    ev_norm = [n for n in source.normalisation.values() if n.get("kind") == "events"]
    bins = [int(n["bins"]) for n in ev_norm if "bins" in n]
    t0s = [str(n["t0"]) for n in ev_norm if "t0" in n]
    event_t0 = t0s[0] if t0s else cfg.event_t0 or "interval"
    if source.kind == "path" and ev_norm:  # an export's voxel grids: recorded t0, or interval without one
        own = t0s[0] if t0s else "interval"
        if cfg.event_t0 is not None and cfg.event_t0 != own:
            raise MmdsError(f"--event-t0 {cfg.event_t0}: the encoder {source.path} was trained on voxel grids "
                            f"with t0 {own}: leave --event-t0 out or pass {own}")
        event_t0 = own
    return make_env(cfg.env, modalities=mods, cameras=list(source.cameras) or None, size=source.hw,
                    condition=condition, seed=seed, action_repeat=cfg.action_repeat, profile=cfg.profile,
                    event_bins=bins[0] if bins else 5,  # the voxel grid the encoder was trained on
                    event_t0=event_t0, env_options=dict(cfg.env_options))


def episode_metrics(infos: list[dict], metrics: Sequence[Metric] | None = None) -> dict:
    """Means (and rates) over episodes' final infos of the env family's metrics, e.g. nav's
    ``success_rate``, ``success_std``, ``spl_mean``, ``spl_std`` ...; {} without them.

    ``metrics``: the family's (``EnvFamily.metrics``); None: those of every registered family.
    Each metric is averaged over the infos that carry it.
    """
    if metrics is None:
        metrics = [m for f in registered_families().values() for m in f.metrics]
    out = {}
    for m in metrics:
        vals = [float(i[m.key]) for i in infos if m.key in i]
        if vals:
            v = np.array(vals)
            out[m.row], out[m.std_row] = float(v.mean()), float(v.std())
    return out


class SeedRun:
    """State shared by the SAC and PPO loops of one seed: envs, features, agent, logs, checkpoints."""

    def __init__(self, cfg: EvalConfig, seed: int, folder: Path, progress):
        self.cfg, self.seed, self.folder, self.progress = cfg, seed, folder, progress
        self.device = resolve_device(cfg.device)
        source = resolve(cfg.encoder, cfg.modalities, cfg.cameras, cfg.size, cfg.frame_stack,
                         depth_clip=self._depth_clip(cfg, seed), seed=seed, fusion=cfg.fusion,
                         encoder_options=cfg.encoder_options, event_t0=cfg.event_t0)
        self.finetune = cfg.encoder in ("scratch", "got") or (cfg.mode == "finetune" and source.kind == "path")
        self.eval_envs = {c: make_eval_env(cfg, source, c, seed + EVAL_SEED_OFFSET) for c in cfg.eval_conditions}
        self._extra_envs: dict[str, list] = {}  # the lockstep evaluation's other environments per condition
        probe = next(iter(self.eval_envs.values()))
        self.action_space = probe.action_space
        self.discrete = int(getattr(self.action_space, "n", 0) or 0)  # nav actions=discrete: PPO, categorical
        if self.discrete and cfg.algo == "sac":
            from mmds.errors import MmdsError

            raise MmdsError("SAC needs continuous actions: use --algo ppo for actions=discrete, or drop it")
        self.action_dim = 1 if self.discrete else int(np.prod(self.action_space.shape))
        self.aux = self.aux_opt = None
        if cfg.aux:  # the method's own module is the agent's encoder: both losses train one set of weights
            from mmds.finetune.joint import aux_optimizer, build_aux

            torch.manual_seed(seed)
            self.aux = build_aux(cfg.aux, source, self.action_dim, cfg.aux_options, seed, self.device)
            source.encoder = self.aux.export_encoder()
            self.aux_opt = aux_optimizer(self.aux, cfg.aux_weight)
        if "goal" in probe.observation_space.spaces and source.pixels:
            source.with_goal()  # nav: the goal reaches the agent (GoT's goal token, or appended features)
        self.feat = Features(source, self.finetune, self.device)
        self.source = source
        self.state_dim = int(probe.observation_space["state"].shape[0])
        self.action_repeat = probe.action_repeat
        self.acfg = agent_config(cfg)
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        dim = self.state_dim if source.kind == "state" else self.feat.dim
        self.agent = self._agent(dim)
        self.frame, self.episode = 0, 0
        self.next_eval = 0
        self.t0 = time.perf_counter()
        folder.mkdir(parents=True, exist_ok=True)
        self.ckpt = folder / "checkpoint.pt"

    @staticmethod
    def _depth_clip(cfg: EvalConfig, seed: int) -> float:
        if "depth" not in (cfg.modalities or SCRATCH_MODALITIES) or cfg.encoder not in ("scratch", "random", "got"):
            return 1.0
        if cfg.family.defaults.depth_clip is not None:
            return cfg.family.defaults.depth_clip  # nav: Depth Matters §3.5, clipped at 5 m, then scaled to [0, 1]
        from mmds.envs import make_env

        env = make_env(cfg.env, modalities=("state",), seed=seed)
        clip = env.depth_max
        env.close()
        return clip

    def _agent(self, dim: int):
        enc = self.feat.encoder if self.finetune else None
        if self.cfg.algo == "sac":
            from mmds.finetune.sac import SAC

            return SAC(dim, self.action_dim, self.acfg, enc).to(self.device)
        from mmds.finetune.ppo import PPO

        return PPO(dim, self.action_dim, self.acfg, enc, discrete=self.discrete).to(self.device)

    def env_action(self, a: np.ndarray) -> np.ndarray:
        """[-1, 1] -> the action bounds (a discrete agent's action is already its index)."""
        if self.discrete:
            return np.array([int(np.clip(np.rint(np.asarray(a).reshape(-1)[0]), 0, self.discrete - 1))])
        lo, hi = self.action_space.low, self.action_space.high
        return (lo + (np.clip(a, -1, 1) + 1) * 0.5 * (hi - lo)).astype(np.float32)

    def aux_update(self, b: dict) -> float:
        """One step of the pretraining method's loss on the replay batch (un-augmented: the method
        augments as it did in pretraining); it trains the encoder and the method's heads only."""
        batch = {"obs": self.feat.batch_input(b, "obs"), "next_obs": self.feat.batch_input(b, "next"),
                 "action": torch.from_numpy(b["action"]).to(self.device),
                 "reward": torch.from_numpy(b["reward"]).to(self.device)}
        from mmds.finetune.joint import aux_step

        return aux_step(self.aux, self.aux_opt, batch, self.gen, bf16=bool(getattr(self.agent, "bf16", False)))

    # ---- evaluation -----------------------------------------------------------------------
    def evaluate(self, label: int) -> None:
        """Deterministic episodes on every evaluation condition, logged at frame ``label`` (the
        scheduled frame: seeds whose episodes end at different frames stay comparable). Up to
        ``eval_batch`` episodes run together (:mod:`mmds.finetune.lockstep`), each in its own
        environment with the seed episode ``j`` always had."""
        n = min(self.cfg.eval_episodes, self.cfg.eval_batch)
        recurrent = getattr(self.agent, "recurrent", False)  # PPO with a GRU: its state carried per episode
        enc = self.feat.encoder
        if enc is not None:
            enc.eval()  # greedy rollouts: no training-time input noise (GoT)
        for cond in self.eval_envs:
            envs = self._eval_envs(cond, n)
            returns, finals = [], []
            every = [self.seed * 1000 + EVAL_SEED_OFFSET + j for j in range(self.cfg.eval_episodes)]
            for j0 in range(0, len(every), n):
                seeds = every[j0:j0 + n]
                pipes = BatchPipes(self.source, len(seeds), enc, self.finetune, self.device)
                r, f = lockstep_episodes(envs[:len(seeds)], seeds, pipes, self.agent, self.env_action, recurrent)
                returns += r
                finals += f
            self.log("metrics.jsonl", {"frame": label, "frame_actual": self.frame, "condition": cond,
                                       "return_mean": float(np.mean(returns)),
                                       "return_std": float(np.std(returns)), "episodes": len(returns),
                                       **episode_metrics(finals, self.cfg.family.metrics),
                                       "time": round(time.perf_counter() - self.t0, 2)})
        if enc is not None and self.finetune:
            enc.train()

    def _eval_envs(self, cond: str, n: int) -> list:
        """``n`` environments of condition ``cond``: the first made at start-up, the others on first use."""
        extra = self._extra_envs.setdefault(cond, [])
        while len(extra) < n - 1:
            extra.append(make_eval_env(self.cfg, self.source, cond, self.seed + EVAL_SEED_OFFSET))
        return [self.eval_envs[cond], *extra]

    def maybe_evaluate(self) -> None:
        while self.frame >= self.next_eval and self.next_eval < self.cfg.frames:
            self.evaluate(self.next_eval)
            self.next_eval += self.cfg.eval_every

    def final_evaluate(self) -> None:
        self.maybe_evaluate()
        rows = read_jsonl(self.folder / "metrics.jsonl")
        if not rows or rows[-1]["frame"] != self.cfg.frames:  # not already done before an interruption
            self.evaluate(self.cfg.frames)
        while self.next_eval <= self.cfg.frames:  # continued to more --frames: this point is not evaluated again
            self.next_eval += self.cfg.eval_every

    def log(self, name: str, row: dict) -> None:
        with open(self.folder / name, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    # ---- checkpoints ----------------------------------------------------------------------
    def save(self, extra: dict) -> None:
        lines = {n: count_lines(self.folder / n) for n in ("metrics.jsonl", "train.jsonl")}
        state = {"agent": self.agent.state_dict(), "optim": self.agent.optim_state(), "frame": self.frame,
                 "episode": self.episode, "next_eval": self.next_eval, "rng": self.rng.bit_generator.state,
                 "gen": self.gen.get_state(), "torch_rng": torch.get_rng_state(), "lines": lines, **extra}
        save_checkpoint(state, self.ckpt)

    def load(self) -> dict:
        ck = load_checkpoint(self.ckpt, self.device)
        self.agent.load_state_dict(ck["agent"])
        self.agent.load_optim_state(ck["optim"])
        self.frame, self.episode, self.next_eval = ck["frame"], ck["episode"], ck["next_eval"]
        self.rng.bit_generator.state = ck["rng"]
        self.gen.set_state(ck["gen"])
        torch.set_rng_state(ck["torch_rng"])
        for name, n in ck["lines"].items():  # rows written after the checkpoint are redone
            truncate_lines(self.folder / name, n)
        return ck

    # ---- outputs --------------------------------------------------------------------------
    def finish(self) -> dict:
        from safetensors.torch import save_file

        from mmds.finetune.policy import export_policy
        from mmds.fsio import write_json_atomic

        export_policy(self, self.folder / "policy")
        critic = self.agent.critic if self.cfg.algo == "sac" else self.agent.v
        save_file({k: v.detach().cpu().contiguous() for k, v in critic.state_dict().items()},
                  str(self.folder / "critic.safetensors"))
        rows = read_jsonl(self.folder / "metrics.jsonl")
        write_csv(rows, self.folder / "metrics.csv")
        plot_curves([self.folder], self.folder / "curves.png")
        final = {}
        for c in self.cfg.eval_conditions:
            last = [r for r in rows if r["condition"] == c]
            final[c] = last[-1]["return_mean"] if last else None
        summary = {"seed": self.seed, "frames": self.frame, "episodes": self.episode, "final_return": final,
                   "seconds": round(time.perf_counter() - self.t0, 1), "encoder_kind": self.source.kind,
                   "trained_encoder": self.finetune, "action_repeat": self.action_repeat,
                   "precision": "bf16" if getattr(self.agent, "bf16", False) else "fp32"}
        write_json_atomic(self.folder / "summary.json", summary)
        return summary
