"""The ``dmc`` env family (:mod:`mmds.envs.families`): every dm_control suite task, ``dmc:<domain>-<task>``.

Registered on import (``mmds.envs`` imports it); mujoco and dm_control load only when an environment
is built or an id is checked.
"""

from __future__ import annotations

from mmds.envs.families import FamilyDefaults, register_family
from mmds.envs.registry import parse_env_id
from mmds.errors import MmdsError


def check_dmc(env_id: str, env_options: dict | None = None) -> None:
    """A one-line error for an unknown ``dmc:`` task, or for task options (dm_control tasks take none)."""
    parse_env_id(env_id)
    if env_options:
        raise MmdsError(f"{env_id}: task options ({', '.join(env_options)}) apply to nav: tasks only")


@register_family("dmc", check=check_dmc, defaults=FamilyDefaults(size=84, eval_every=10_000, eval_episodes=10),
                 usage="'dmc:<domain>-<task>', e.g. dmc:cartpole-swingup")
def make_dmc(env_id: str, **kwargs):
    """A dm_control suite task with every mmds modality (:class:`~mmds.envs.dmc.DMCMultiModalEnv`)."""
    from mmds.envs.dmc import DMCMultiModalEnv  # here: mujoco / dm_control load only when an env is built

    opts = kwargs.pop("env_options", None)
    if opts:
        check_dmc(env_id, opts)  # refuses task options for dm_control tasks
    return DMCMultiModalEnv(env_id, **kwargs)
