"""``mmds eval``: train SAC or PPO on an encoder's features online, evaluate on several conditions.

``RUN/`` (``--out``) gets ``config.json`` (resolved options, versions, command line), one folder per
seed ``seed_<s>/`` with ``metrics.jsonl`` + ``metrics.csv`` (evaluation rows: frame, condition,
return mean / std over the deterministic episodes), ``train.jsonl`` (one row per training episode
or PPO update), ``curves.png``, ``checkpoint.pt`` (+ ``replay/`` chunks; resumed with
``--resume``), and at the end ``policy/`` (loadable by ``mmds collect --policy``),
``critic.safetensors`` and ``summary.json``; then ``RUN/summary.json`` and ``RUN/curves.png``
over all seeds.

Frames are environment frames (agent steps x action repeat, the pixel-RL convention). Evaluation
runs at frame 0, every ``eval_every`` frames and at the end: ``eval_episodes`` deterministic
episodes on each evaluation condition, with the same episode seeds every time.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mmds.checkpoint import load_checkpoint, save_checkpoint
from mmds.device import resolve_device
from mmds.errors import MmdsError, choose
from mmds.finetune.observe import BLIND_DIM, KINDS, SCRATCH_MODALITIES, ObservationPipe, Source, resolve, to_inputs

ALGOS = ("sac", "ppo")
#: DrQ's per-task SAC settings beyond action repeat (Kostrikov et al. 2020, Table 1): cheetah learns at 2e-4
SAC_TASK_DEFAULTS = {"cheetah": {"lr": 2e-4}}
MODES = ("frozen", "finetune")
EVAL_SEED_OFFSET = 100_000


@dataclass
class EvalConfig:
    encoder: str = "scratch"  # an exported encoder folder, scratch, random, state or blind
    mode: str = "frozen"
    algo: str = "sac"
    env: str = "dmc:cartpole-swingup"
    modalities: tuple[str, ...] = ()  # empty: an exported encoder's own; scratch / random rgb, depth
    cameras: tuple[str, ...] = ()
    size: int = 84
    frame_stack: int = 3  # scratch / random (an exported encoder brings its own)
    condition: str = "normal"
    eval_conditions: tuple[str, ...] = ("normal",)
    frames: int = 100_000
    seeds: int = 3
    seed: int = 0  # first seed; seeds are seed, seed + 1, ...
    eval_every: int = 10_000
    eval_episodes: int = 10
    checkpoint_every: int = 10_000
    action_repeat: int | None = None
    profile: str = "fast"
    parallel: int = 1  # seeds run in this many processes
    device: str = "auto"
    out: str = "runs/eval"
    resume: bool = False
    aux: str = ""  # a method trained jointly with SAC (mmds.finetune.joint): ddm, dmr, deepmdp, curl, ...
    aux_weight: float = 1.0  # scales the --aux method's learning rate (its own Adam: a loss weight would not)
    aux_options: dict = field(default_factory=dict)  # the method's options (its --option k=v)
    options: dict = field(default_factory=dict)  # agent options (SACConfig / PPOConfig fields)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def agent_config(cfg: EvalConfig):
    from mmds.finetune.ppo import PPOConfig
    from mmds.finetune.sac import SACConfig

    cls = SACConfig if cfg.algo == "sac" else PPOConfig
    known = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(cfg.options) - known)
    if bad:
        raise MmdsError(f"unknown {cfg.algo} option {bad[0]!r}: choose from {', '.join(sorted(known))}")
    per_task = SAC_TASK_DEFAULTS.get(cfg.env.removeprefix("dmc:").split("-")[0], {}) if cfg.algo == "sac" else {}
    return cls(**(per_task | cfg.options))


def check(cfg: EvalConfig) -> None:
    """Every user mistake we can see before starting, as one-line errors."""
    from mmds.envs.conditions import get_condition
    from mmds.envs.registry import parse_env_id

    if cfg.algo not in ALGOS:
        raise choose("algorithm", cfg.algo, ALGOS)
    if cfg.mode not in MODES:
        raise choose("mode", cfg.mode, MODES)
    if cfg.encoder in ("random", "state", "blind") and cfg.mode == "finetune":
        raise MmdsError(f"--encoder {cfg.encoder} is not trained: use --mode frozen"
                        + (" (or --encoder scratch to train a fresh conv4)" if cfg.encoder == "random" else ""))
    for name, v in (("--frames", cfg.frames), ("--seeds", cfg.seeds), ("--eval-every", cfg.eval_every),
                    ("--eval-episodes", cfg.eval_episodes), ("--parallel", cfg.parallel)):
        if v < 1:
            raise MmdsError(f"{name} must be at least 1, got {v}")
    parse_env_id(cfg.env)
    for c in (cfg.condition, *cfg.eval_conditions):
        get_condition(c)
    if not cfg.eval_conditions:
        raise MmdsError("--eval-conditions is empty: give at least one, e.g. normal")
    agent_config(cfg)
    if cfg.aux:
        from mmds.finetune.joint import AUX_METHODS

        if cfg.aux not in AUX_METHODS:
            raise choose("--aux method", cfg.aux, AUX_METHODS)
        fresh = cfg.encoder == "scratch"
        if cfg.algo != "sac" or (not fresh and (cfg.mode != "finetune" or cfg.encoder in KINDS)):
            raise MmdsError("--aux trains a method's losses jointly with SAC: it needs --algo sac and either "
                            "--encoder scratch or an --encoder exported by `mmds pretrain` with --mode finetune")
    if cfg.encoder not in KINDS and not Path(cfg.encoder).is_dir():
        raise MmdsError(f"--encoder {cfg.encoder!r}: not an exported encoder folder nor one of {', '.join(KINDS)}")


def evaluate(cfg: EvalConfig, progress=None) -> dict:
    """All seeds of one configuration; returns RUN/summary.json's content."""
    from mmds.datasets.layout import write_json_atomic
    from mmds.versions import versions

    check(cfg)
    resolve(cfg.encoder, cfg.modalities, cfg.cameras, cfg.size, cfg.frame_stack, 1.0, cfg.seed)  # its errors first
    from mmds.perf import tune_malloc

    tune_malloc()
    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise MmdsError(f"output folder {out} is not empty: add --resume to continue it, or choose a new --out")
    if cfg.resume and (out / "config.json").is_file():
        old = json.loads((out / "config.json").read_text())["config"]
        fixed = [k for k in ("encoder", "mode", "algo", "env", "modalities", "condition", "seed", "size", "aux")
                 if old.get(k) != cfg.to_dict()[k]]
        if fixed:
            raise MmdsError(f"--resume: {out} was run with a different --{fixed[0].replace('_', '-')} "
                            f"({old.get(fixed[0])!r})")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", {"config": cfg.to_dict(), "agent": dataclasses.asdict(agent_config(cfg)),
                                            "versions": versions(), "command": sys.argv})
    seeds = list(range(cfg.seed, cfg.seed + cfg.seeds))
    t0 = time.perf_counter()
    if cfg.parallel > 1 and len(seeds) > 1:
        results = _parallel(cfg, seeds, progress)
    else:
        results = [run_seed(cfg, s, out / f"seed_{s}", progress) for s in seeds]
    summary = summarise(cfg, results, time.perf_counter() - t0)
    write_json_atomic(out / "summary.json", summary)
    plot_curves([out], out / "curves.png")
    return summary


def _seed_worker(cfg_dict: dict, seed: int, folder: str, queue) -> dict:
    import os

    from mmds.perf import tune_malloc

    tune_malloc()
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, cfg_dict["parallel"])))  # no oversubscription
    cfg = EvalConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_dict.items()})
    return run_seed(cfg, seed, Path(folder), progress=queue.put)


def _parallel(cfg: EvalConfig, seeds: list[int], progress) -> list[dict]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # no GL context or torch threads inherited
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(min(cfg.parallel, len(seeds)), mp_context=ctx) as pool:
            futs = [pool.submit(_seed_worker, cfg.to_dict(), s, str(Path(cfg.out) / f"seed_{s}"), queue)
                    for s in seeds]
            while not all(f.done() for f in futs):
                try:
                    n = queue.get(timeout=0.2)
                    if progress:
                        progress(n)
                except Exception:  # noqa: BLE001 - queue.Empty through the manager proxy
                    pass
            return [f.result() for f in futs]


# ---- one seed ---------------------------------------------------------------------------------
class _Features:
    """How observations become what the agent and the replay buffer hold."""

    def __init__(self, source: Source, finetune: bool, device):
        self.source, self.finetune, self.device = source, finetune, device
        self.pipe = ObservationPipe(source)
        enc = source.encoder
        if enc is not None:
            enc.to(device)
            if not finetune:
                enc.eval().requires_grad_(False)
        self.encoder = enc

    @property
    def dim(self) -> int:
        if self.source.kind == "blind":
            return BLIND_DIM
        return int(self.encoder.feature_dim) if self.encoder is not None else -1

    def columns(self, state_dim: int) -> tuple[dict, int]:
        """Replay columns and frame stack."""
        if self.finetune:
            cols = {}
            for f, c in self.source.streams.items():
                dt = np.uint8 if self.source.normalisation[f]["kind"] == "rgb" else np.float16
                cols[f] = ((c, self.source.size, self.source.size), dt)
            return cols, self.source.frame_stack
        dim = state_dim if self.source.kind == "state" else self.dim
        return {"h": ((dim,), np.float32)}, 1

    def observe(self, obs: dict, first: bool) -> dict[str, np.ndarray]:
        """Advance the frame stack with ``obs``; the row the replay buffer stores for it."""
        kind = self.source.kind
        if kind == "state":
            return {"h": np.asarray(obs["state"], np.float32)}
        if kind == "blind":
            return {"h": np.zeros(BLIND_DIM, np.float32)}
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
            return to_inputs({f: batch[f"{prefix}.{f}"] for f in self.source.streams}, self.device)
        return torch.from_numpy(batch[f"{prefix}.h"]).to(self.device)


def _make_env(cfg: EvalConfig, source: Source, condition: str, seed: int):
    from mmds.envs.dmc import DMCMultiModalEnv

    mods = tuple(dict.fromkeys((*source.modalities, "state")))
    bins = [int(n["bins"]) for n in source.normalisation.values() if n.get("kind") == "events" and "bins" in n]
    return DMCMultiModalEnv(cfg.env, modalities=mods, cameras=list(source.cameras) or None, size=source.size,
                            condition=condition, seed=seed, action_repeat=cfg.action_repeat, profile=cfg.profile,
                            event_bins=bins[0] if bins else 5)  # the voxel grid the encoder was trained on


class _Run:
    """State shared by the SAC and PPO loops of one seed: envs, features, agent, logs, checkpoints."""

    def __init__(self, cfg: EvalConfig, seed: int, folder: Path, progress):
        self.cfg, self.seed, self.folder, self.progress = cfg, seed, folder, progress
        self.device = resolve_device(cfg.device)
        source = resolve(cfg.encoder, cfg.modalities, cfg.cameras, cfg.size, cfg.frame_stack,
                         depth_clip=self._depth_clip(cfg, seed), seed=seed)
        self.finetune = cfg.encoder == "scratch" or (cfg.mode == "finetune" and source.kind == "path")
        self.eval_envs = {c: _make_env(cfg, source, c, seed + EVAL_SEED_OFFSET) for c in cfg.eval_conditions}
        probe = next(iter(self.eval_envs.values()))
        self.action_space = probe.action_space
        self.action_dim = int(np.prod(self.action_space.shape))
        self.aux = self.aux_opt = None
        if cfg.aux:  # the method's own module is the agent's encoder: both losses train one set of weights
            from mmds.finetune.joint import aux_optimizer, build_aux

            torch.manual_seed(seed)
            self.aux = build_aux(cfg.aux, source, self.action_dim, cfg.aux_options, seed, self.device)
            source.encoder = self.aux.export_encoder()
            self.aux_opt = aux_optimizer(self.aux, cfg.aux_weight)
        self.feat = _Features(source, self.finetune, self.device)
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
        if "depth" not in (cfg.modalities or SCRATCH_MODALITIES) or cfg.encoder not in ("scratch", "random"):
            return 1.0
        from mmds.envs.dmc import DMCMultiModalEnv

        env = DMCMultiModalEnv(cfg.env, modalities=("state",), seed=seed)
        clip = env.depth_max
        env.close()
        return clip

    def _agent(self, dim: int):
        enc = self.feat.encoder if self.finetune else None
        if self.cfg.algo == "sac":
            from mmds.finetune.sac import SAC

            return SAC(dim, self.action_dim, self.acfg, enc).to(self.device)
        from mmds.finetune.ppo import PPO

        return PPO(dim, self.action_dim, self.acfg, enc).to(self.device)

    def env_action(self, a: np.ndarray) -> np.ndarray:
        """[-1, 1] -> the action bounds."""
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
        scheduled frame: seeds whose episodes end at different frames stay comparable)."""
        for cond, env in self.eval_envs.items():
            feat = _Features(self.source, self.finetune, self.device)  # its own frame stack
            feat.encoder = self.feat.encoder
            returns = []
            for j in range(self.cfg.eval_episodes):
                obs, _ = env.reset(seed=self.seed * 1000 + EVAL_SEED_OFFSET + j)
                row, ret, done = feat.observe(obs, True), 0.0, False
                while not done:
                    a = self.agent.act(feat.agent_input(row), deterministic=True)[0].cpu().numpy()
                    obs, r, term, trunc, _ = env.step(self.env_action(a))
                    ret += r
                    done = term or trunc
                    if not done:
                        row = feat.observe(obs, False)
                returns.append(ret)
            self.log("metrics.jsonl", {"frame": label, "frame_actual": self.frame, "condition": cond,
                                       "return_mean": float(np.mean(returns)),
                                       "return_std": float(np.std(returns)), "episodes": len(returns),
                                       "time": round(time.perf_counter() - self.t0, 2)})

    def maybe_evaluate(self) -> None:
        while self.frame >= self.next_eval and self.next_eval < self.cfg.frames:
            self.evaluate(self.next_eval)
            self.next_eval += self.cfg.eval_every

    def final_evaluate(self) -> None:
        self.maybe_evaluate()
        rows = _read_jsonl(self.folder / "metrics.jsonl")
        if not rows or rows[-1]["frame"] != self.cfg.frames:  # not already done before an interruption
            self.evaluate(self.cfg.frames)

    def log(self, name: str, row: dict) -> None:
        with open(self.folder / name, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    # ---- checkpoints ----------------------------------------------------------------------
    def save(self, extra: dict) -> None:
        lines = {n: _count_lines(self.folder / n) for n in ("metrics.jsonl", "train.jsonl")}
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
            _truncate_lines(self.folder / name, n)
        return ck

    # ---- outputs --------------------------------------------------------------------------
    def finish(self) -> dict:
        from safetensors.torch import save_file

        from mmds.datasets.layout import write_json_atomic
        from mmds.finetune.policy import export_policy

        export_policy(self, self.folder / "policy")
        critic = self.agent.critic if self.cfg.algo == "sac" else self.agent.v
        save_file({k: v.detach().cpu().contiguous() for k, v in critic.state_dict().items()},
                  str(self.folder / "critic.safetensors"))
        rows = _read_jsonl(self.folder / "metrics.jsonl")
        _write_csv(rows, self.folder / "metrics.csv")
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


def run_seed(cfg: EvalConfig, seed: int, folder: Path, progress=None) -> dict:
    """Train and evaluate one seed in ``folder`` (resuming from its checkpoint with ``cfg.resume``)."""
    if (folder / "summary.json").is_file() and cfg.resume:
        done = json.loads((folder / "summary.json").read_text())
        if done["frames"] >= cfg.frames:
            return done  # finished; a larger --frames continues it from its last checkpoint
        (folder / "summary.json").unlink()
    if cfg.algo == "sac":
        return _sac_loop(_Run(cfg, seed, folder, progress))
    return _ppo_loop(_Run(cfg, seed, folder, progress))


def _sac_loop(run: _Run) -> dict:
    from mmds.finetune.replay import FrameReplay

    cfg, acfg, feat = run.cfg, run.acfg, run.feat
    cols, stack = feat.columns(run.state_dim)
    total_steps = -(-cfg.frames // run.action_repeat)
    # one frame per step plus each episode's first frame (episodes are >= 10 steps)
    capacity = min(acfg.replay_size, total_steps + total_steps // 10 + 16)
    replay = FrameReplay(cols, run.action_dim, capacity=capacity, stack=stack)
    step = 0
    if cfg.resume and run.ckpt.is_file():
        ck = run.load()
        if run.aux is not None:
            run.aux.load_state_dict(ck["aux"])
            run.aux_opt.load_state_dict(ck["aux_opt"])
        replay.load(run.folder / "replay", ck["replay_frames"], ck["replay_start"])
        step = ck["step"]
        if run.progress:
            run.progress(run.frame)
    else:
        for n in ("metrics.jsonl", "train.jsonl"):
            (run.folder / n).unlink(missing_ok=True)
    env = _make_env(cfg, run.source, cfg.condition, run.seed)
    last_ckpt = run.frame

    def save():
        replay.save(run.folder / "replay")
        aux = {"aux": run.aux.state_dict(), "aux_opt": run.aux_opt.state_dict()} if run.aux is not None else {}
        run.save({"step": step, "replay_frames": replay.n, "replay_start": replay.n, **aux})  # next episode: n

    while run.frame < cfg.frames:
        run.maybe_evaluate()
        obs, _ = env.reset(seed=int(run.rng.integers(2**31)))
        row = feat.observe(obs, True)
        replay.add_first(row)
        ret, done, stats, ep_steps = 0.0, False, [], 0
        t_ep = time.perf_counter()
        while not done and run.frame < cfg.frames:
            if step < acfg.seed_steps:
                a = run.rng.uniform(-1, 1, run.action_dim).astype(np.float32)
            else:
                a = run.agent.act(feat.agent_input(row), gen=run.gen)[0].cpu().numpy()
            obs, r, term, trunc, info = env.step(run.env_action(a))
            done = term or trunc
            row = feat.observe(obs, False)
            replay.add(a, r, 0.0 if term else 1.0, row)
            ret += r
            step += 1
            ep_steps += 1
            run.frame += run.action_repeat
            if step >= acfg.seed_steps and len(replay) >= 1:
                b = replay.sample(acfg.batch_size, run.rng)
                stats.append(run.agent.update(feat.batch_input(b, "obs"), torch.from_numpy(b["action"]).to(run.device),
                                              torch.from_numpy(b["reward"]).to(run.device),
                                              torch.from_numpy(b["discount"]).to(run.device),
                                              feat.batch_input(b, "next"), gen=run.gen))
                if run.aux is not None:
                    stats[-1]["aux_loss"] = run.aux_update(b)
            if run.progress:
                run.progress(run.action_repeat)
        run.episode += 1
        means = {k: float(np.mean([s[k] for s in stats if k in s])) for k in dict.fromkeys(k for s in stats for k in s)}
        run.log("train.jsonl", {"frame": run.frame, "episode": run.episode, "return": ret, "steps": ep_steps,
                                "fps": round(ep_steps * run.action_repeat / max(time.perf_counter() - t_ep, 1e-9), 1),
                                **means})
        if run.frame - last_ckpt >= cfg.checkpoint_every and run.frame < cfg.frames:
            save()
            last_ckpt = run.frame
    run.final_evaluate()
    save()
    env.close()
    return run.finish()


def _ppo_loop(run: _Run) -> dict:
    cfg, acfg, feat = run.cfg, run.acfg, run.feat
    if cfg.resume and run.ckpt.is_file():
        run.load()
        if run.progress:
            run.progress(run.frame)
    else:
        for n in ("metrics.jsonl", "train.jsonl"):
            (run.folder / n).unlink(missing_ok=True)
    N, T = acfg.num_envs, acfg.rollout_steps
    envs = [_make_env(cfg, run.source, cfg.condition, run.seed * 100 + i) for i in range(N)]
    feats = [feat] + [_Features(run.source, run.finetune, run.device) for _ in range(N - 1)]
    for f in feats[1:]:
        f.encoder = feat.encoder
    rows = [f.observe(e.reset(seed=int(run.rng.integers(2**31)))[0], True) for f, e in zip(feats, envs, strict=True)]
    ep_ret = np.zeros(N)

    def stacked() -> dict[str, np.ndarray]:
        """{feature: (N, S, C, H, W)}: every environment's current frame stack, gathered once."""
        cur = [f.pipe.current() for f in feats]
        return {k: np.stack([c[k] for c in cur]) for k in run.source.streams}

    def batch_of(rs: list[dict], frames: dict | None = None):
        if run.finetune:
            return to_inputs(frames if frames is not None else stacked(), run.device)
        return torch.from_numpy(np.stack([r["h"] for r in rs])).to(run.device)

    while run.frame < cfg.frames:
        run.maybe_evaluate()
        obs_buf, act_buf, logp_buf, val_buf = [], [], [], []
        rew, disc, done_buf, next_val = (np.zeros((T, N), np.float32) for _ in range(4))
        finished = []
        for t in range(T):
            frames = stacked() if run.finetune else None
            x = batch_of(rows, frames)
            a, logp, v = run.agent.act(x, gen=run.gen)
            obs_buf.append(frames if run.finetune else x.cpu())
            act_buf.append(a.cpu())
            logp_buf.append(logp.cpu())
            val_buf.append(v.cpu().numpy())
            for i, env in enumerate(envs):
                obs, r, term, trunc, _ = env.step(run.env_action(a[i].cpu().numpy()))
                rew[t, i], disc[t, i], done_buf[t, i] = r, 0.0 if term else 1.0, float(term or trunc)
                ep_ret[i] += r
                if term or trunc:  # value of the final observation, then a fresh episode
                    last = feats[i].observe(obs, False)
                    next_val[t, i] = 0.0 if term else float(run.agent.value(feats[i].agent_input(last)).item())
                    finished.append(ep_ret[i])
                    ep_ret[i] = 0.0
                    run.episode += 1
                    rows[i] = feats[i].observe(env.reset(seed=int(run.rng.integers(2**31)))[0], True)
                else:
                    rows[i] = feats[i].observe(obs, False)
            if run.agent.scaler is not None:
                rew[t] = run.agent.scaler(rew[t], done_buf[t])
            run.frame += N * run.action_repeat
            if run.progress:
                run.progress(N * run.action_repeat)
        last_v = run.agent.value(batch_of(rows)).cpu().numpy()
        vals = np.stack(val_buf)
        for t in range(T):  # V(o_t+1): the next step's value unless the episode ended at t
            nv = vals[t + 1] if t + 1 < T else last_v
            next_val[t] = np.where(done_buf[t] > 0, next_val[t], nv)
        adv, ret = run.agent.gae(rew, disc, vals, next_val, done_buf, acfg.discount, acfg.gae_lambda)
        if run.finetune:
            obs_all = {k: np.concatenate([o[k] for o in obs_buf]) for k in run.source.streams}
            obs_t = to_inputs(obs_all, run.device)
        else:
            obs_t = torch.cat(obs_buf).to(run.device)
        m = run.agent.update(obs_t, torch.cat(act_buf).to(run.device), torch.cat(logp_buf).to(run.device),
                             torch.from_numpy(adv.reshape(-1)).to(run.device),
                             torch.from_numpy(ret.reshape(-1)).to(run.device), run.rng)
        run.log("train.jsonl", {"frame": run.frame, "episodes": run.episode,
                                "return": float(np.mean(finished)) if finished else None, **m})
        if run.frame < cfg.frames:
            run.save({})
    run.final_evaluate()
    run.save({})
    for e in envs:
        e.close()
    return run.finish()


# ---- summaries and figures --------------------------------------------------------------------
def summarise(cfg: EvalConfig, results: list[dict], seconds: float) -> dict:
    per = {c: [r["final_return"].get(c) for r in results] for c in cfg.eval_conditions}
    return {"run": str(Path(cfg.out).resolve()), "encoder": cfg.encoder, "mode": cfg.mode, "algo": cfg.algo,
            "env": cfg.env, "condition": cfg.condition, "frames": cfg.frames, "seeds": [r["seed"] for r in results],
            "final_return": per,
            "final_return_mean": {c: float(np.mean(v)) if all(x is not None for x in v) else None
                                  for c, v in per.items()},
            "seconds": round(seconds, 1), "label": label(cfg)}


def label(cfg: EvalConfig) -> str:
    p = Path(cfg.encoder)
    name = (p.parent.name if (p / "encoder.json").is_file() else p.name) if p.is_dir() else cfg.encoder
    name += f"+{cfg.aux}" if cfg.aux else ""
    return f"{name} ({cfg.mode}, {cfg.algo})" if cfg.encoder not in ("state", "blind", "scratch") else \
        f"{name} ({cfg.algo})"


def plot_curves(runs: list[Path], png: Path, labels: list[str] | None = None) -> None:
    """Evaluation return vs frames: one panel per condition, one line per run (mean over seeds, ±std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [load_curves(r) for r in runs]
    conds = list(dict.fromkeys(c for cv in curves for c in cv))
    if not conds:
        return
    fig, axes = plt.subplots(1, len(conds), figsize=(5 * len(conds), 3.6), squeeze=False)
    for ax, cond in zip(axes[0], conds, strict=True):
        for i, cv in enumerate(curves):
            if cond not in cv:
                continue
            frames, mean, std = cv[cond]
            name = labels[i] if labels else runs[i].name
            ax.plot(frames, mean, label=name, marker="o" if len(frames) <= 25 else None, markersize=3)
            ax.fill_between(frames, mean - std, mean + std, alpha=0.2)
        ax.set_title(f"condition: {cond}")
        ax.set_xlabel("environment frames")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)


def load_curves(run: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """condition -> (frames, mean over seeds, std over seeds) for a run folder or one seed's folder."""
    seed_dirs = sorted(run.glob("seed_*")) or [run]
    per_seed = [_read_jsonl(d / "metrics.jsonl") for d in seed_dirs]
    out = {}
    for cond in dict.fromkeys(r["condition"] for rows in per_seed for r in rows):
        series = [{r["frame"]: r["return_mean"] for r in rows if r["condition"] == cond} for rows in per_seed]
        frames = sorted(set.intersection(*(set(s) for s in series if s))) if any(series) else []
        if not frames:
            continue
        vals = np.array([[s[f] for f in frames] for s in series if s])
        out[cond] = (np.array(frames), vals.mean(0), vals.std(0))
    return out


def _read_jsonl(p: Path) -> list[dict]:
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.is_file() else []


def _write_csv(rows: list[dict], p: Path) -> None:
    import csv

    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def _count_lines(p: Path) -> int:
    return len(p.read_text().splitlines()) if p.is_file() else 0


def _truncate_lines(p: Path, n: int) -> None:
    if p.is_file():
        lines = p.read_text().splitlines()
        p.write_text("".join(x + "\n" for x in lines[:n]))
