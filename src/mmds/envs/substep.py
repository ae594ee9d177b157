"""One dm_control step without its observation, for the substeps of an action repeat.

An action repeat of 8 (DrQ's cartpole) calls dm_control's ``control.Environment.step`` 8 times and
reads only the last observation; each call also builds the task's observation dict (cartpole: 64 us,
about 0.45 ms of a 4 ms environment step thrown away). :func:`step_without_observation` is that
``step`` (dm_control 1.0.x, pinned) minus the observation, which it still computes when the episode
ends on this substep (then it is the one read). Physics, rewards, the step count and termination are
dm_control's own calls in dm_control's order; ``tests/test_env.py`` checks whole episodes equal to
stepping through ``step`` for the dm_control suite and navigation.
"""

from __future__ import annotations

import dm_env
from dm_control.rl import control


def step_without_observation(env: control.Environment, action) -> dm_env.TimeStep:
    """``env.step(action)``, with ``observation`` None unless the step is the episode's last."""
    if env._reset_next_step:
        return env.reset()
    task, physics = env._task, env._physics
    task.before_step(action, physics)
    physics.step(env._n_sub_steps)
    task.after_step(physics)
    reward = task.get_reward(physics)
    env._step_count += 1
    discount = 1.0 if env._step_count >= env._step_limit else task.get_termination(physics)
    if discount is None:
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, None)
    env._reset_next_step = True
    observation = task.get_observation(physics)
    if env._flat_observation:
        observation = control.flatten_observation(observation)
    return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
