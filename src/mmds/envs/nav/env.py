"""``nav:pointgoal``: RGB-D point-goal navigation as a gymnasium environment with every mmds modality.

:class:`NavEnv` is :class:`~mmds.envs.dmc.DMCMultiModalEnv` (the same one-pass renderer, sensor
models, conditions, events, segmentation) over the task of :mod:`mmds.envs.nav.task`. Beyond the
dm_control streams it observes ``goal`` = (distance m, bearing rad) of the goal in the robot frame;
``state`` is (distance, bearing, v, omega) and ``physics`` the robot's (x, y, yaw) and velocities.
Every step's ``info`` holds the task's metrics (success, collisions, path length, shortest path,
SPL; see :meth:`~mmds.envs.nav.task.PointGoal.metrics`) and the reward terms.

Actions: continuous ``(v, omega)`` in [0, v_max] x [-w_max, w_max] (GoT-SAC), or with
``actions="discrete"`` a ``Discrete(3)`` space: forward 0.25 m / turn left 30 deg / turn right 30 deg.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

from mmds.envs.dmc import DMCMultiModalEnv
from mmds.envs.nav import task as nav_task
from mmds.errors import MmdsError, choose
from mmds.spec import StreamSpec

TASKS = ("pointgoal",)
DEPTH_MAX = 10.0  # m stored in datasets (encoders clip further: GoT at 5 m)


def parse_nav_id(env_id: str) -> tuple[str, str]:
    if not isinstance(env_id, str) or not env_id.startswith("nav:"):
        raise MmdsError(f"unknown task {env_id!r}: nav tasks are {', '.join('nav:' + t for t in TASKS)}")
    name = env_id[4:]
    if name not in TASKS:
        raise choose("nav task", env_id, [f"nav:{t}" for t in TASKS])
    return "nav", name


def nav_options(options: dict) -> nav_task.NavOptions:
    """Task options from keyword arguments / ``--env-option k=v`` (values converted to the field types)."""
    fields = {f.name: f for f in dataclasses.fields(nav_task.NavOptions)}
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
    return nav_task.NavOptions(**out).check()


class NavEnv(DMCMultiModalEnv):
    """Point-goal navigation with RGB, depth, events, segmentation, goal and state streams."""

    def __init__(self, env_id: str = "nav:pointgoal", modalities=("rgb", "depth", "state"), cameras=None,
                 size=(128, 160), **kwargs):
        import inspect

        base = set(inspect.signature(DMCMultiModalEnv.__init__).parameters)
        task_opts = {k: kwargs.pop(k) for k in list(kwargs) if k not in base and k != "env_options"}
        task_opts.update(kwargs.pop("env_options", None) or {})
        self.options = nav_options(task_opts)
        super().__init__(env_id, modalities=modalities, cameras=cameras, size=size, **kwargs)
        if self.options.actions == "discrete":
            self.action_space = gym.spaces.Discrete(len(nav_task.DISCRETE))

    # ---- DMCMultiModalEnv hooks --------------------------------------------------------------
    @staticmethod
    def _parse_id(env_id: str) -> tuple[str, str]:
        return parse_nav_id(env_id)

    def _load(self, seed: int):
        opts = self.options
        if self.condition.layouts:
            opts = dataclasses.replace(opts, layouts=self.condition.layouts).check()
            self.options = opts
        return nav_task.load(opts, seed)

    def _default_camera(self):
        return "head"

    def _extra_observation(self, ts) -> dict[str, np.ndarray]:
        return {"goal": np.asarray(ts.observation["goal"], np.float32)}

    def _extra_streams(self) -> list[StreamSpec]:
        return [StreamSpec("goal", "goal", (2,), "float32", "m, rad", {"kind": "none"}, None, ["distance", "bearing"])]

    @property
    def depth_max(self) -> float:
        return DEPTH_MAX

    # ---- gymnasium API --------------------------------------------------------------------------
    @property
    def nav(self) -> nav_task.PointGoal:
        return self._dmc.task

    def command(self, action) -> np.ndarray:
        """An action of this env's space -> the (v m/s, omega rad/s) command."""
        if self.options.actions == "discrete":
            a = int(np.asarray(action).reshape(-1)[0])
            if not 0 <= a < len(nav_task.DISCRETE):
                raise MmdsError(f"discrete nav action {a}: choose 0 (forward), 1 (left) or 2 (right)")
            dist, turn = nav_task.DISCRETE[a]
            dt = self.options.control_timestep
            return np.array([dist / dt, turn / dt])
        return np.asarray(action, np.float64).reshape(2)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        info.update(self.nav.metrics())
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(self.command(action))
        if self.nav.succeeded or (self.nav.collided and self.options.collision == "terminate"):
            # dm_control ends an episode at its step limit before asking the task: a goal or collision on
            # the last step is still terminal (no bootstrapping past the +100 / -100)
            terminated, truncated, info["discount"] = True, False, 0.0
        info.update(self.nav.metrics())
        info["reward_terms"] = dict(self.nav.terms)
        return obs, reward, terminated, truncated, info

    def expert_action(self, lookahead: float = 0.5) -> np.ndarray:
        """The shortest-path follower's action: steer to the point ``lookahead`` metres along the grid
        geodesic (planned with extra clearance where it can be), turning on the spot when facing more
        than 20 deg away from it (continuous), or the stride that best follows it (discrete)."""
        t = self.nav
        x, y, yaw = self.physics.robot_pose()
        cell = t.layout.cell(x, y)
        path = t.expert_geodesic().path(cell)
        if len(path) < 2 or np.hypot(t.goal[0] - x, t.goal[1] - y) < lookahead:
            tx, ty = t.goal
        else:
            tx, ty = t.layout.centre(*path[min(len(path) - 1, max(1, int(round(lookahead / 0.1))))])
        err = (np.arctan2(ty - y, tx - x) - yaw + np.pi) % (2 * np.pi) - np.pi
        o = self.options
        if o.actions == "discrete":
            return np.array([0 if abs(err) < np.deg2rad(20) else (1 if err > 0 else 2)])
        w = float(np.clip(3.0 * err, -o.w_max, o.w_max))
        v = float(o.v_max * np.cos(err) ** 2) if abs(err) < np.deg2rad(20) else 0.0
        return np.array([v, w], np.float32)

    def describe(self) -> dict:
        d = super().describe()
        d["task_options"] = dataclasses.asdict(self.options)
        if self.options.actions == "discrete":
            d["action"] = {"shape": [1], "discrete": len(nav_task.DISCRETE),
                           "meaning": ["forward 0.25 m", "turn left 30 deg", "turn right 30 deg"]}
        return d
