"""``mmds eval``'s options (:class:`EvalConfig`), the agent configuration they resolve to, and the
checks that turn every mistake visible before a run into a one-line error."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from mmds.envs import check_env_id
from mmds.envs.conditions import get_condition
from mmds.envs.families import EnvFamily, families_with_layouts, family_of
from mmds.errors import MmdsError, choose
from mmds.finetune.observe import KINDS

ALGOS = ("sac", "ppo")
#: DrQ's per-domain SAC settings of dm_control tasks beyond action repeat (Kostrikov et al. 2020, Table 1):
#: cheetah learns at 2e-4. Settings of a whole env family (nav: GoT-SAC's) are the family's
#: (mmds.envs.families: FamilyDefaults.sac)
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
    size: int | tuple[int, int] = 0  # side or (height, width); 0: the task's (84; nav 128 x 160)
    frame_stack: int = 0  # scratch / random / got; 0: 3 (DrQ) or 1 for got (an exported encoder brings its own)
    fusion: str = "early"  # got: early | parallel | late (Depth Matters §3.4)
    encoder_options: dict = field(default_factory=dict)  # scratch / got build options (got: width, blocks, ...)
    condition: str = "normal"
    eval_conditions: tuple[str, ...] = ("normal",)
    frames: int = 100_000
    seeds: int = 3
    seed: int = 0  # first seed; seeds are seed, seed + 1, ...
    eval_every: int = 0  # frames; 0: the task's (10k; nav 15k)
    eval_episodes: int = 0  # 0: the task's (10; nav 50)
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
    env_options: dict = field(default_factory=dict)  # task options (nav: layouts, collision, actions, ...)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @property
    def family(self) -> EnvFamily:
        """The env family of ``env`` (its prefix's entry in :mod:`mmds.envs.families`); MmdsError if unknown."""
        return family_of(str(self.env))


def resolved(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` with the task family's defaults in place of its zeros (size, cameras, eval schedule, frame stack)."""
    d = cfg.family.defaults
    size = cfg.size if cfg.size else d.size
    if isinstance(size, list | tuple):
        size = (int(size[0]), int(size[1]))
        size = size[0] if size[0] == size[1] else size
    cams = tuple(cfg.cameras) or tuple(d.cameras)
    return dataclasses.replace(cfg, size=size, cameras=cams, eval_every=cfg.eval_every or d.eval_every,
                               eval_episodes=cfg.eval_episodes or d.eval_episodes,
                               frame_stack=cfg.frame_stack or (1 if cfg.encoder == "got" else 3))


def agent_config(cfg: EvalConfig):
    from mmds.finetune.ppo import PPOConfig
    from mmds.finetune.sac import SACConfig

    cls = SACConfig if cfg.algo == "sac" else PPOConfig
    known = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(cfg.options) - known)
    if bad:
        raise MmdsError(f"unknown {cfg.algo} option {bad[0]!r}: choose from {', '.join(sorted(known))}")
    family = cfg.family
    domain = cfg.env.removeprefix("dmc:").split("-")[0] if family.prefix == "dmc" else None
    per_task = (dict(family.defaults.sac) | SAC_TASK_DEFAULTS.get(domain, {})) if cfg.algo == "sac" else {}
    return cls(**(per_task | cfg.options))


def check(cfg: EvalConfig) -> None:
    """Every user mistake we can see before starting, as one-line errors."""
    cfg = resolved(cfg)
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
    check_env_id(cfg.env, cfg.env_options)
    for c in (cfg.condition, *cfg.eval_conditions):
        if get_condition(c).layouts and not cfg.family.layouts:
            owners = ", ".join(f"{p}:" for p in families_with_layouts()) or "no"
            raise MmdsError(f"condition {c!r}: layouts= applies to {owners} tasks only")
    if cfg.fusion not in ("early", "parallel", "late"):
        raise choose("--fusion", cfg.fusion, ("early", "parallel", "late"))
    if cfg.frame_stack < 1:
        raise MmdsError(f"--frame-stack must be at least 1, got {cfg.frame_stack}")
    if not cfg.eval_conditions:
        raise MmdsError("--eval-conditions is empty: give at least one, e.g. normal")
    agent_config(cfg)
    if cfg.aux:
        from mmds.pretrain import registry

        if cfg.aux not in registry.aux_names():
            raise choose("--aux method", cfg.aux, registry.aux_names())
        fresh = cfg.encoder == "scratch"
        if cfg.algo != "sac" or (not fresh and (cfg.mode != "finetune" or cfg.encoder in KINDS)):
            raise MmdsError("--aux trains a method's losses jointly with SAC: it needs --algo sac and either "
                            "--encoder scratch or an --encoder exported by `mmds pretrain` with --mode finetune")
    if cfg.encoder not in KINDS and not Path(cfg.encoder).is_dir():
        raise MmdsError(f"--encoder {cfg.encoder!r}: not an exported encoder folder nor one of {', '.join(KINDS)}")

