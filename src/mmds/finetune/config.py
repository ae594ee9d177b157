"""``mmds eval``'s options (:class:`EvalConfig`), the agent configuration they resolve to, and the
checks that turn every mistake visible before a run into a one-line error."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mmds import protocols
from mmds.config import check_fields, opt, parse_values, to_dict
from mmds.errors import MmdsError, choose
from mmds.kinds import CSV, FRAMES, KV, SIZE
from mmds.pretrain import registry

if TYPE_CHECKING:
    from mmds.envs.families import EnvFamily

# mmds.envs (the family registry, conditions) is imported inside the functions that use it: the package
# loads SciPy (~1.4 s), and the command line builds its options from this module

ALGOS = ("sac", "ppo")
#: per-domain SAC settings of dm_control tasks beyond action repeat (DrQ's and CURL's appendix tables):
#: cheetah learns at 2e-4. Settings of a whole env family (nav: GoT-SAC's) are the family's
#: (mmds.envs.families: FamilyDefaults.sac)
SAC_TASK_DEFAULTS = {"cheetah": {"lr": 2e-4}}
MODES = ("frozen", "finetune")
REPLAYS = ("uniform", "prioritized")  # SAC's replay buffer (--option replay=)
EVENT_T0 = ("interval", "first")  # voxel grids' time origin (mmds.sensors.representations)
EVAL_SEED_OFFSET = 100_000
#: --encoder kinds besides an exported encoder's folder (mmds.finetune.observe)
KINDS = ("scratch", "got", "random", "state", "blind")

@dataclass
class EvalConfig:
    """Options of ``mmds eval``, built by :func:`mmds.config.from_dict` from the command line, ``--config``
    files, sweep files and a run's ``config.json`` alike; ``None``: the task family's or encoder's default."""

    LABEL = "`mmds eval`"

    encoder: str = opt("scratch", "An exported encoder folder (e.g. runs/a2c/encoder), or scratch (fresh conv4 trained "
                       "by RL), got (fresh goal-guided transformer, GoT-SAC), random (frozen untrained conv4), state, "
                       "blind.")
    mode: str = opt("frozen", "frozen (features cached in the replay buffer) or finetune (DrQ-style: the critic "
                    "trains the encoder).")
    algo: str | None = opt(None, "sac or ppo (default: the --protocol's, else sac).")
    protocol: str | None = opt(None, protocols.help_text())
    env: str = opt("dmc:cartpole-swingup", "Task id, dmc:<domain>-<task> or nav:pointgoal.")
    modalities: tuple[str, ...] = opt((), "Image modalities (rgb,depth,events; gray for --encoder got). Default: an "
                                      "exported encoder's own streams; rgb,depth for scratch / random / got.",
                                      kind=CSV)
    cameras: tuple[str, ...] = opt((), "Cameras for scratch / random (default: the task's usual one).", kind=CSV)
    size: int | tuple[int, int] | None = opt(None, "Image size for scratch / random / got: N or WxH pixels "
                                             "(default: the task family's, 84; nav 160x128).", kind=SIZE)
    frame_stack: int | None = opt(None, "Frames stacked for scratch / random / got (default 3, got 1; 4 with rgb "
                                  "gives GoT's 4RGB).")
    event_t0: str | None = opt(None, "Voxel-grid time origin of events for scratch / random: interval (the frame "
                               "interval's start) or first (the first event's timestamp, DMR Eq. 8); default: an "
                               "exported encoder's own, else interval.")
    fusion: str = opt("early", "--encoder got: early, parallel or late (Depth Matters §3.4).")
    encoder_options: dict = opt({}, "Build option of scratch / got key=value (repeatable), e.g. width=128.", kind=KV,
                                flag="--encoder-option")
    condition: str = opt("normal", "Training condition (see `mmds envs`).")
    eval_conditions: tuple[str, ...] = opt(("normal",), "Comma-separated evaluation conditions (held-out ones "
                                           "included).", kind=CSV)
    frames: int = opt(100_000, "Environment frames per seed (action repeat included): 100k, 1M.", kind=FRAMES)
    seeds: int = opt(3, "Number of seeds.", bounds=(1, 1000))
    seed: int = opt(0, "First seed; seeds are seed, seed + 1, ...")
    eval_every: int | None = opt(None, "Frames between evaluations (default: the task family's, 10k; nav 15k, about "
                                 "50 episodes).", kind=FRAMES)
    eval_episodes: int | None = opt(None, "Deterministic episodes per evaluation and condition (default: the task "
                                    "family's, 10; nav 50).")
    eval_batch: int = opt(16, "Evaluation episodes stepped together, one batched encoder and policy forward per "
                          "step; 1: one at a time (the numbers of mmds before 2026-12-18, bit for bit; batches "
                          "round differently, within 0.2% of a return).", bounds=(1, 64))
    checkpoint_every: int = opt(10_000, "Frames between checkpoints.", kind=FRAMES, bounds=(1, None))
    action_repeat: int | None = opt(None, "Physics steps per action (default: the task's usual, cartpole 8).",
                                    bounds=(1, 1000))
    profile: str = opt("fast", "Visual profile: fast or standard.")
    parallel: int = opt(1, "Seeds run in this many processes.")
    device: str = opt("auto", "auto, cpu or cuda[:N].")
    out: str = opt("runs/eval", "Run folder (new, or with --resume).")
    resume: bool = opt(False, "Continue every seed from its last checkpoint.")
    aux: str = opt("", "Train a method's losses jointly with SAC (" + ", ".join(registry.aux_names()) + "). With "
                   "--encoder scratch the method's own encoder starts fresh (the DDM / DMR papers' protocol); with an "
                   "exported encoder (--mode finetune) its pretraining run continues online.")
    aux_weight: float = opt(1.0, "Scales the --aux method's learning rate (it has its own Adam, which a loss weight "
                            "would not change).", bounds=(0, None))
    aux_options: dict = opt({}, "Option of the --aux method key=value (repeatable), e.g. mask_ratio=0.", kind=KV,
                            flag="--aux-option")
    options: dict = opt({}, "Agent option key=value (repeatable), e.g. batch_size=256, lr=1e-3, num_envs=8.",
                        kind=KV, flag="--option")
    env_options: dict = opt({}, "Task option key=value (repeatable), e.g. actions=discrete, collision=count.",
                            kind=KV, flag="--env-option")

    def to_dict(self) -> dict:
        return to_dict(self)

    def check(self) -> EvalConfig:
        """Every user mistake visible before starting, as one-line errors (:func:`check`)."""
        check(self)
        return self

    @property
    def family(self) -> EnvFamily:
        """The env family of ``env`` (its prefix's entry in :mod:`mmds.envs.families`); MmdsError if unknown."""
        from mmds.envs.families import family_of

        return family_of(str(self.env))


#: EvalConfig fields a protocol may set, as the command line names them
_FLAGS = {"algo": "--algo", "modalities": "--modalities", "size": "--size", "frame_stack": "--frame-stack",
          "event_t0": "--event-t0",
          "action_repeat": "--action-repeat", "eval_episodes": "--eval-episodes", "eval_every": "--eval-every"}
FRESH = ("scratch", "random", "got")  # encoder kinds built here: the protocol's inputs apply to them


def protocol_context(cfg: EvalConfig) -> dict:
    """What a protocol's settings depend on: env family, dm_control domain, --aux method, algorithm."""
    family = cfg.family.prefix
    domain = cfg.env.removeprefix("dmc:").split("-")[0] if family == "dmc" else None
    return {"family": family, "domain": domain, "aux": cfg.aux or None,
            "algo": protocols.algorithm(cfg.protocol, cfg.algo)}


def _protocol_fields(cfg: EvalConfig) -> tuple[EvalConfig, list[protocols.Deviation]]:
    """``cfg`` with its protocol's EvalConfig fields and task options filled in where unset; the deviations."""
    p = protocols.get(cfg.protocol)
    if p is None:
        return dataclasses.replace(cfg, algo=cfg.algo or "sac"), []
    ctx = protocol_context(cfg)
    inputs = ("modalities", "size", "frame_stack", "event_t0")  # an exported encoder brings its own
    values = {k: s for k, s in p.values("eval", ctx).items() if k not in inputs or cfg.encoder in FRESH}
    given = {k: getattr(cfg, k) for k in values}
    filled, devs = protocols.fill(values, given, lambda k: _FLAGS.get(k, "--" + k.replace("_", "-")))
    env, env_devs = protocols.fill(p.values("env", ctx), dict(cfg.env_options), lambda k: f"--env-option {k}")
    filled["algo"] = filled.get("algo") or ctx["algo"]
    return dataclasses.replace(cfg, **filled, env_options=env), devs + env_devs


def protocol_deviations(cfg: EvalConfig) -> list[protocols.Deviation]:
    """The options given explicitly that differ from ``cfg.protocol``'s values (fields, task and agent options)."""
    if protocols.get(cfg.protocol) is None:
        return []
    filled, devs = _protocol_fields(cfg)
    return devs + _agent_values(filled)[2]


def resolved(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` with its protocol's settings, then the task family's defaults, in place of what is unset (algorithm,
    size, cameras, eval schedule, frame stack)."""
    cfg = _protocol_fields(cfg)[0]
    d = cfg.family.defaults
    size = cfg.size if cfg.size else d.size
    if isinstance(size, list | tuple):
        size = (int(size[0]), int(size[1]))
        size = size[0] if size[0] == size[1] else size
    cams = tuple(cfg.cameras) or tuple(d.cameras)
    return dataclasses.replace(cfg, size=size, cameras=cams, eval_every=cfg.eval_every or d.eval_every,
                               eval_episodes=cfg.eval_episodes or d.eval_episodes,
                               frame_stack=cfg.frame_stack or (1 if cfg.encoder == "got" else 3))


def _agent_values(cfg: EvalConfig) -> tuple[type, dict, list[protocols.Deviation]]:
    """The agent's config class and options: the task's defaults, then the protocol's, then ``--option`` (given
    wins); the deviations."""
    from mmds.finetune.ppo import PPOConfig
    from mmds.finetune.sac import SACConfig

    ctx = protocol_context(cfg)
    algo = ctx["algo"]
    cls = SACConfig if algo == "sac" else PPOConfig
    given = parse_values(cls, cfg.options, "--option", label=algo)
    per_task = (dict(cfg.family.defaults.sac) | SAC_TASK_DEFAULTS.get(ctx["domain"], {})) if algo == "sac" else {}
    p = protocols.get(cfg.protocol)
    if p is None:
        return cls, per_task | given, []
    filled, devs = protocols.fill(p.values(algo, ctx), given, lambda k: f"--option {k}")
    return cls, per_task | filled, devs


def agent_config(cfg: EvalConfig):
    """The SACConfig / PPOConfig of ``cfg``: task defaults < protocol < ``--option``."""
    cls, values, _ = _agent_values(cfg)
    return cls(**values)


#: SAC options and their bounds (inclusive), checked before a run starts
SAC_BOUNDS = {"augment_k": (1, 16), "augment_m": (1, 16), "encoder_tau": (0.0, 1.0), "critic_tau": (0.0, 1.0),
              "per_alpha": (0.0, 10.0), "per_beta": (0.0, 1.0), "alpha_beta1": (0.0, 0.999999), "trunk_dim": (0, 8192)}


def check_sac(acfg) -> None:
    """One-line errors for SAC options out of range (``--option augment_k=0``, ``per_beta=2``, ...)."""
    if acfg.replay not in REPLAYS:
        raise choose("--option replay", acfg.replay, REPLAYS)
    for k, (lo, hi) in SAC_BOUNDS.items():
        v = getattr(acfg, k)
        if not lo <= v <= hi:
            raise MmdsError(f"--option {k}={v}: choose a value in [{lo}, {hi}]")


def check(cfg: EvalConfig) -> None:
    """Every user mistake we can see before starting, as one-line errors."""
    check_fields(cfg)
    protocols.get(cfg.protocol)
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
    from mmds.envs import check_env_id
    from mmds.envs.conditions import get_condition
    from mmds.envs.families import families_with_layouts

    check_env_id(cfg.env, cfg.env_options)
    for c in (cfg.condition, *cfg.eval_conditions):
        if get_condition(c).layouts and not cfg.family.layouts:
            owners = ", ".join(f"{p}:" for p in families_with_layouts()) or "no"
            raise MmdsError(f"condition {c!r}: layouts= applies to {owners} tasks only")
    if cfg.event_t0 is not None and cfg.event_t0 not in EVENT_T0:
        raise choose("--event-t0", cfg.event_t0, EVENT_T0)
    if cfg.fusion not in ("early", "parallel", "late"):
        raise choose("--fusion", cfg.fusion, ("early", "parallel", "late"))
    if cfg.frame_stack < 1:
        raise MmdsError(f"--frame-stack must be at least 1, got {cfg.frame_stack}")
    if not cfg.eval_conditions:
        raise MmdsError("--eval-conditions is empty: give at least one, e.g. normal")
    acfg = agent_config(cfg)
    if cfg.algo == "sac":
        check_sac(acfg)
    if cfg.aux:
        if cfg.aux not in registry.aux_names():
            raise choose("--aux method", cfg.aux, registry.aux_names())
        fresh = cfg.encoder == "scratch"
        if cfg.algo != "sac" or (not fresh and (cfg.mode != "finetune" or cfg.encoder in KINDS)):
            raise MmdsError("--aux trains a method's losses jointly with SAC: it needs --algo sac and either "
                            "--encoder scratch or an --encoder exported by `mmds pretrain` with --mode finetune")
    if cfg.encoder not in KINDS and not Path(cfg.encoder).is_dir():
        raise MmdsError(f"--encoder {cfg.encoder!r}: not an exported encoder folder nor one of {', '.join(KINDS)}")

