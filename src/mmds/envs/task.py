"""The task an environment composes: what differs between env families, and nothing else.

:class:`~mmds.envs.dmc.DMCMultiModalEnv` owns rendering, sensors, streams and the gymnasium API; it
asks its :class:`EnvTask` for the dm_control environment (physics, reward, proprioception), the
default camera and action repeat, the depth range, any streams beyond images / state / physics, how
an action becomes a dm_control action, and what the task adds to ``info`` and ``describe()``.
:class:`SuiteTask` is a dm_control suite task (``dmc:<domain>-<task>``); ``nav:`` provides
:class:`mmds.envs.nav.env.NavTask`. :class:`BaseTask` holds the defaults both start from.
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from dm_control import suite
from dm_control.rl import control

from mmds.envs.conditions import Condition
from mmds.envs.families import families_with_layouts
from mmds.envs.registry import DEFAULT_CAMERA, default_action_repeat, parse_env_id
from mmds.errors import MmdsError
from mmds.spec import StreamSpec


class EnvTask(Protocol):
    """What a task family gives the multi-modal environment (one object per environment)."""

    domain: str  # e.g. "cartpole", "nav": describe()["domain"]
    name: str  # e.g. "swingup", "pointgoal": describe()["task"]

    def load(self, condition: Condition, seed: int) -> control.Environment:
        """The dm_control environment of the task under ``condition``, its task seeded with ``seed``."""
        ...

    def default_camera(self) -> int | str:
        """The camera used when none is named (an id or a model camera name)."""
        ...

    def default_action_repeat(self) -> int:
        """Physics control steps per agent step when none is given."""
        ...

    def depth_max(self, physics) -> float:
        """Upper end (m) of the depth range worth storing for this task."""
        ...

    def extra_streams(self) -> list[StreamSpec]:
        """Streams beyond images, ``state`` and ``physics`` (nav: ``goal``), in observation order."""
        ...

    def extra_observation(self, ts) -> dict[str, np.ndarray]:
        """The values of :meth:`extra_streams` at dm_control time step ``ts``."""
        ...

    def action_space(self, spec) -> gym.Space:
        """The gymnasium action space over the dm_control action ``spec``."""
        ...

    def command(self, action) -> np.ndarray:
        """An action of :meth:`action_space` -> the dm_control action (float64)."""
        ...

    def reset_info(self) -> dict[str, Any]:
        """What the task adds to ``info`` after a reset (nav: its metrics)."""
        ...

    def end_step(self, terminated: bool, truncated: bool, info: dict) -> tuple[bool, bool]:
        """After a step: add to ``info`` (in place) and return the final (terminated, truncated)."""
        ...

    def describe(self, d: dict) -> dict:
        """The environment's description ``d`` with the task's own entries (task options ...)."""
        ...


class BaseTask:
    """Defaults of :class:`EnvTask` for a task with only images, state and physics and a Box action."""

    domain: str = ""
    name: str = ""

    def default_camera(self) -> int | str:
        return 0

    def default_action_repeat(self) -> int:
        return default_action_repeat(self.domain)

    def depth_max(self, physics) -> float:
        """Twice the model's spatial extent, rounded up to 0.5 m: it covers the bodies and the
        floor near them; farther surfaces (sky, horizon) are clipped by encoders and writers."""
        return float(np.ceil(2.0 * physics.model.stat.extent * 2.0) / 2.0)

    def extra_streams(self) -> list[StreamSpec]:
        return []

    def extra_observation(self, ts) -> dict[str, np.ndarray]:
        return {}

    def action_space(self, spec) -> gym.Space:
        return gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32), dtype=np.float32)

    def command(self, action) -> np.ndarray:
        return np.asarray(action, dtype=np.float64)

    def reset_info(self) -> dict[str, Any]:
        return {}

    def end_step(self, terminated: bool, truncated: bool, info: dict) -> tuple[bool, bool]:
        return terminated, truncated

    def describe(self, d: dict) -> dict:
        return d


def refuse_layouts(condition: Condition) -> None:
    """A one-line error for a ``layouts=`` condition on a family without procedural layouts."""
    if condition.layouts:
        owners = ", ".join(f"{p}:" for p in families_with_layouts()) or "no"
        raise MmdsError(f"condition {condition.name!r}: layouts= applies to {owners} tasks only")


class SuiteTask(BaseTask):
    """A dm_control suite task, ``dmc:<domain>-<task>`` (DrQ's default cameras and action repeats)."""

    def __init__(self, env_id: str):
        self.domain, self.name = parse_env_id(env_id)

    def load(self, condition: Condition, seed: int) -> control.Environment:
        refuse_layouts(condition)
        return suite.load(self.domain, self.name, task_kwargs={"random": seed})

    def default_camera(self) -> int | str:
        return DEFAULT_CAMERA.get(self.domain, 0)
