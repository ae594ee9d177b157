"""The registry of environment families: an env id's prefix (``dmc:``, ``nav:`` ...) -> its :class:`EnvFamily`.

A family is registered once, where it is defined, in the style of dm_control's ``@SUITE.add``::

    @register_family("toy", check=check_toy, defaults=FamilyDefaults(size=64, eval_every=5_000, eval_episodes=5),
                     metrics=(Metric("score", label="score"),), usage="toy:<task>")
    def make_toy(env_id, **kwargs):
        ...  # build and return the gymnasium environment

Everything that depends on the family reads it here: ``mmds.make_env`` / ``check_env_id``, ``mmds eval``'s
defaults (image size, cameras, evaluation schedule, SAC settings, depth clip), the metrics an evaluation
logs beyond the return and the columns ``mmds report`` adds for them. This module imports nothing heavy
(no torch, mujoco or dm_control): families build their environments lazily.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from mmds.errors import MmdsError


@dataclass(frozen=True)
class Metric:
    """One per-episode metric a family's environment puts into the episode's last ``info``.

    ``mmds eval`` logs, per evaluation, its mean over the episodes as ``row`` (``<key>_<agg>``, e.g.
    ``success_rate``, ``spl_mean``) and the standard deviation as ``<key>_std``; a metric with a ``label``
    is also a column of ``mmds report`` (named by the label), and ``curve`` plots ``curves_<row>.png``.
    """

    key: str  # info key, e.g. "success" (bool), "spl" (0-1), "collisions" (count), "path_length" (m)
    agg: str = "mean"  # "mean", or "rate" for a 0/1 outcome: only the evaluation-row name changes
    label: str = ""  # report column; "" keeps the metric out of the report
    curve: bool = False  # report plots its learning curve

    @property
    def row(self) -> str:
        """The evaluation-row key of the mean over episodes (``success_rate``, ``spl_mean``)."""
        return f"{self.key}_{self.agg}"

    @property
    def std_row(self) -> str:
        """The evaluation-row key of the standard deviation over episodes (``spl_std``)."""
        return f"{self.key}_std"


@dataclass(frozen=True)
class FamilyDefaults:
    """What ``0`` / empty means in ``mmds eval`` / ``mmds collect`` for a family's tasks."""

    size: int | tuple[int, int]  # image side, or (height, width) in pixels
    eval_every: int  # environment frames between evaluations
    eval_episodes: int  # deterministic episodes per evaluation and condition
    cameras: tuple[str, ...] = ()  # empty: the task's own default camera
    sac: Mapping[str, Any] = field(default_factory=dict)  # SACConfig fields for every task of the family
    depth_clip: float | None = None  # m at which fresh encoders clip depth; None: the env's depth_max

    def __post_init__(self) -> None:
        object.__setattr__(self, "sac", MappingProxyType(dict(self.sac)))  # frozen: no shared mutable default

    @property
    def hw(self) -> tuple[int, int]:
        """The default image size as (height, width) pixels."""
        return (self.size, self.size) if isinstance(self.size, int) else (int(self.size[0]), int(self.size[1]))


@dataclass(frozen=True)
class EnvFamily:
    """A family of tasks sharing an id prefix (``<prefix>:<name>``), its factory, check and defaults."""

    prefix: str  # "dmc", "nav": ids are "<prefix>:..."
    make: Callable[..., Any]  # make(env_id, **make_env keywords) -> gymnasium.Env
    check: Callable[[str, dict], None]  # check(env_id, env_options): one-line MmdsError, builds nothing
    defaults: FamilyDefaults
    metrics: tuple[Metric, ...] = ()  # beyond the return, in evaluation rows (and report columns)
    layouts: bool = False  # whether `layouts=` conditions apply (procedurally generated scenes)
    usage: str = ""  # how an id of the family is written, for error messages
    note: str = ""  # one line for `mmds envs` (action repeat, task options)

    def owns(self, env_id: str) -> bool:
        """Whether ``env_id`` (``"<prefix>:..."``) belongs to this family."""
        return isinstance(env_id, str) and env_id.startswith(self.prefix + ":")

    @property
    def metric_keys(self) -> tuple[str, ...]:
        """The info keys of the family's metrics (``("success", "spl", ...)``)."""
        return tuple(m.key for m in self.metrics)

    @property
    def columns(self) -> dict[str, str]:
        """Evaluation-row key -> report column label (nav: ``{"success_rate": "success", ...}``)."""
        return {m.row: m.label for m in self.metrics if m.label}

    @property
    def curves(self) -> tuple[str, ...]:
        """Evaluation-row keys ``mmds report`` plots learning curves of (``curves_<row>.png``)."""
        return tuple(m.row for m in self.metrics if m.curve)


_FAMILIES: dict[str, EnvFamily] = {}


def register_family(prefix: str, *, check: Callable[[str, dict], None], defaults: FamilyDefaults,
                    metrics: tuple[Metric, ...] = (), layouts: bool = False, usage: str = "", note: str = ""):
    """Decorator: register the decorated factory ``make(env_id, **kwargs)`` as the family ``prefix``.

    Registering a prefix again replaces the family (a module reloaded, a test's own family).
    Returns the factory unchanged.
    """
    if not prefix or ":" in prefix:
        raise MmdsError(f"env family prefix {prefix!r}: give a name without ':' (ids are '<prefix>:<task>')")

    def add(make: Callable[..., Any]) -> Callable[..., Any]:
        _FAMILIES[prefix] = EnvFamily(prefix, make, check, defaults, tuple(metrics), layouts,
                                      usage or f"{prefix}:<task>", note)
        return make

    return add


def unregister_family(prefix: str) -> None:
    """Remove a family (a test's own); unknown prefixes are ignored."""
    _FAMILIES.pop(prefix, None)


def registered_families() -> dict[str, EnvFamily]:
    """Every registered family by prefix, sorted by prefix (``dmc``, ``nav``, ...)."""
    return dict(sorted(_FAMILIES.items()))


def family_of(env_id: str) -> EnvFamily:
    """The family of ``env_id`` (by its prefix); a one-line MmdsError naming the known ones otherwise."""
    prefix = env_id.split(":", 1)[0] if isinstance(env_id, str) and ":" in env_id else None
    if prefix in _FAMILIES:
        return _FAMILIES[prefix]
    known = registered_families()
    usage = " or ".join(f.usage for f in known.values())
    names = ", ".join(f"{p}:" for p in known)
    raise MmdsError(f"unknown task {env_id!r}: use {usage} (env families: {names}; list tasks with `mmds envs`)")


def families_with_layouts() -> list[str]:
    """Prefixes of the families whose tasks take ``layouts=`` conditions (``["nav"]``)."""
    return [p for p, f in registered_families().items() if f.layouts]


__all__ = ["EnvFamily", "FamilyDefaults", "Metric", "families_with_layouts", "family_of", "registered_families",
           "register_family", "unregister_family"]
