"""Multi-modal tasks: dm_control suite tasks with RGB, depth, segmentation, events and state."""

from __future__ import annotations

from mmds.envs.conditions import CONDITIONS, Condition, get_condition
from mmds.envs.registry import dmc_tasks, parse_env_id
from mmds.errors import MmdsError


def make_env(env_id: str = "dmc:cartpole-swingup", **kwargs):
    """Create a multi-modal Gymnasium environment.

    Args:
        env_id: ``dmc:<domain>-<task>`` for any dm_control suite task, e.g. ``dmc:cheetah-run``, or
            ``nav:pointgoal`` (RGB-D point-goal navigation, :mod:`mmds.envs.nav`; its task options,
            e.g. ``layouts="test"``, ``collision="count"``, ``actions="discrete"``, as keywords or
            ``env_options``).
        modalities: any of ``rgb``, ``depth``, ``segmentation``, ``events``, ``state``
            (``physics`` is always included), as a sequence or a comma-separated string.
        cameras: camera names or ids (default: the literature's camera for the domain).
        size: image side in pixels (``84``, ``128`` ...) or ``(height, width)``.
        condition: ``normal``, ``midnight``, ``dazzling``, ``noisy``, ``occlusion`` or a
            ``+`` combination such as ``midnight+occlusion``.
        seed: seeds the task, sensor noise, event simulator and occlusion draws.
        action_repeat: default per task as in PlaNet / CURL / DrQ.
        profile: ``fast`` (default) or ``standard`` (stock dm_control look).
        events: event-simulator preset name, dict of :class:`~mmds.sensors.EventConfig`
            fields, or a config.
        event_repr: ``voxel`` (B x H x W), ``frame`` (2 x H x W) or ``raw`` (no tensor).
        event_bins: voxel-grid bins B (default 5, as in DMR).
        event_subframes: also render inside the action repeat, for finer event timing.
        occlusion: masked area ratio, overriding the condition's (DDM default 0.2).
    """
    if isinstance(env_id, str) and env_id.startswith("nav:"):
        from mmds.envs.nav.env import NavEnv

        return NavEnv(env_id, **kwargs)
    from mmds.envs.dmc import DMCMultiModalEnv

    opts = kwargs.pop("env_options", None)
    if opts:
        check_env_id(env_id, opts)  # refuses task options for dm_control tasks
    return DMCMultiModalEnv(env_id, **kwargs)


def check_env_id(env_id: str, env_options: dict | None = None) -> None:
    """A one-line error for an unknown task id or task option, without building the environment."""
    if isinstance(env_id, str) and env_id.startswith("nav:"):
        from mmds.envs.nav.env import nav_options, parse_nav_id

        parse_nav_id(env_id)
        nav_options(dict(env_options or {}))
        return
    parse_env_id(env_id)
    if env_options:
        raise MmdsError(f"{env_id}: task options ({', '.join(env_options)}) apply to nav: tasks only")


__all__ = ["check_env_id", "CONDITIONS", "Condition", "dmc_tasks", "get_condition", "make_env", "parse_env_id"]
