"""Environment ids (``dmc:<domain>-<task>``) and the per-task defaults of the pixel-RL literature."""

from __future__ import annotations

from mmds.errors import MmdsError, choose

#: Action repeat per dm_control domain as in PlaNet / CURL / DrQ; other domains use 2 (DrQ-v2).
ACTION_REPEAT = {"cartpole": 8, "reacher": 4, "cheetah": 4, "ball_in_cup": 4, "finger": 2, "walker": 2}
DEFAULT_ACTION_REPEAT = 2
#: Default camera per domain (DrQ / dmc2gym use camera 0, quadruped camera 2).
DEFAULT_CAMERA = {"quadruped": 2}
_ALIASES = {"cup": "ball_in_cup"}


def dmc_tasks() -> list[str]:
    """All ``dmc:<domain>-<task>`` ids of the installed dm_control suite."""
    from dm_control import suite  # here: registry look-ups load dm_control only when asked

    return [f"dmc:{d}-{t}" for d, t in suite.ALL_TASKS]


def parse_env_id(env_id: str) -> tuple[str, str]:
    """``"dmc:cartpole-swingup"`` -> ``("cartpole", "swingup")``; clear error when unknown."""
    from dm_control import suite  # here: registry look-ups load dm_control only when asked

    if not isinstance(env_id, str) or not env_id.startswith("dmc:") or "-" not in env_id:
        raise MmdsError(
            f"unknown task {env_id!r}: use 'dmc:<domain>-<task>', e.g. dmc:cartpole-swingup "
            "(list them with `mmds envs`)"
        )
    domain, task = env_id[4:].split("-", 1)
    domain = _ALIASES.get(domain, domain)
    if (domain, task) not in suite.ALL_TASKS:
        near = [t for t in dmc_tasks() if t.startswith(f"dmc:{domain}-")] or dmc_tasks()
        raise choose("task", env_id, near, "list them with `mmds envs`")
    return domain, task


def default_action_repeat(domain: str) -> int:
    """Physics control steps per agent step of a dm_control domain (``cartpole`` 8, others 2 by default)."""
    return ACTION_REPEAT.get(domain, DEFAULT_ACTION_REPEAT)

