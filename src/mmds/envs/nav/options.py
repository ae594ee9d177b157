"""``nav:`` task ids and task options (:class:`NavOptions`), parsed and checked without building a scene.

Nothing here imports mujoco or dm_control: the ``nav`` env family checks ids and options with it
(``mmds eval`` / ``collect`` before any environment exists).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mmds.envs.nav.layout import layout_seeds
from mmds.errors import MmdsError, choose

TASKS = ("pointgoal",)
ACTIONS = ("continuous", "discrete")
COLLISIONS = ("terminate", "count")
#: discrete mode (A2C / RoboTHOR): forward 0.25 m, turn left 30 deg, turn right 30 deg per step
DISCRETE = ((0.25, 0.0), (0.0, np.deg2rad(30.0)), (0.0, -np.deg2rad(30.0)))


@dataclass(frozen=True)
class NavOptions:
    """Task options (``make_env("nav:pointgoal", layouts="test", collision="count", ...)``)."""

    layouts: str = "train"  # train | test | one layout's seed
    actions: str = "continuous"  # continuous (v, omega) | discrete (forward / left / right)
    collision: str = "terminate"  # terminate | count
    arena: str = "14x8"  # width x depth in metres (Depth Matters Table 2)
    obstacles: int = 10
    interior: bool = True  # partition walls / corridors; False: one empty room (with its obstacles)
    min_goal_distance: float = 6.0  # m, geodesic (Table 2)
    goal_radius: float = 0.5  # xi (m)
    max_steps: int = 300  # agent steps (Table 2)
    v_max: float = 1.0  # m/s (Table 1)
    w_max: float = 2.0  # rad/s
    eta_h: float = 10.0
    eta_a: float = 0.5
    action_weight: float = 0.1  # lambda_a
    success_reward: float = 100.0
    collision_penalty: float = 100.0

    @property
    def size(self) -> tuple[float, float]:
        try:
            w, d = (float(v) for v in str(self.arena).lower().split("x"))
        except ValueError:
            raise MmdsError(f"arena={self.arena!r}: give WIDTHxDEPTH in metres, e.g. 14x8") from None
        return w, d

    @property
    def control_timestep(self) -> float:
        """Seconds per agent step: 0.1 s continuous; a discrete stride takes 0.3 s (0.83 m/s or 100 deg/s,
        inside v_max and w_max)."""
        return 0.1 if self.actions == "continuous" else 0.3

    def check(self) -> NavOptions:
        if self.actions not in ACTIONS:
            raise choose("actions", self.actions, ACTIONS)
        if self.collision not in COLLISIONS:
            raise choose("collision", self.collision, COLLISIONS)
        layout_seeds(self.layouts)
        self.size  # noqa: B018 - parses the arena
        if not 1 <= int(self.max_steps) <= 100_000:
            raise MmdsError(f"max_steps={self.max_steps}: choose 1 to 100000")
        if self.goal_radius <= 0 or self.v_max <= 0 or self.w_max <= 0 or self.min_goal_distance < 0:
            raise MmdsError("goal_radius, v_max and w_max must be > 0 and min_goal_distance >= 0")
        return self


def parse_nav_id(env_id: str) -> tuple[str, str]:
    """``"nav:pointgoal"`` -> ``("nav", "pointgoal")``; a one-line error naming the nav tasks otherwise."""
    if not isinstance(env_id, str) or not env_id.startswith("nav:"):
        raise MmdsError(f"unknown task {env_id!r}: nav tasks are {', '.join('nav:' + t for t in TASKS)}")
    name = env_id[4:]
    if name not in TASKS:
        raise choose("nav task", env_id, [f"nav:{t}" for t in TASKS])
    return "nav", name


def nav_options(options: dict) -> NavOptions:
    """Task options from keyword arguments / ``--env-option k=v`` (values converted to the field types)."""
    fields = {f.name: f for f in dataclasses.fields(NavOptions)}
    out = {}
    for k, v in options.items():
        if k not in fields:
            raise choose("nav option", k, list(fields))
        default = fields[k].default
        try:
            if isinstance(default, bool):
                if str(v).lower() not in ("true", "false", "1", "0"):
                    raise ValueError(v)
                out[k] = str(v).lower() in ("true", "1")
            else:
                out[k] = v if isinstance(default, str) else type(default)(v)
        except (TypeError, ValueError):
            raise MmdsError(f"nav option {k}={v!r}: expected a {type(default).__name__}") from None
    return NavOptions(**out).check()


def check_nav(env_id: str, env_options: dict | None = None) -> None:
    """A one-line error for an unknown ``nav:`` task or task option, without building the scene."""
    parse_nav_id(env_id)
    nav_options(dict(env_options or {}))
