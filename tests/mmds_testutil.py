"""Helpers shared by the tests."""

import numpy as np


def run_steps(env, n: int, seed: int = 0, action: float | None = None):
    """Reset with ``seed`` and take ``n`` steps; returns the list of (obs, info) including the reset."""
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    act_rng = np.random.default_rng(seed)
    for _ in range(n):
        a = (np.full(env.action_space.shape, action, np.float32) if action is not None
             else act_rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        obs, _r, _te, _tr, info = env.step(a)
        out.append((obs, info))
    return out
