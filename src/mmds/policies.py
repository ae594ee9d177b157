"""Behaviour policies for data collection: random, Ornstein–Uhlenbeck, the task's expert (nav: the
shortest-path follower), and saved checkpoints.

Every policy implements :class:`Policy`: ``reset(seed)`` at the start of an episode and
``act(obs) -> action`` (float32, inside the action bounds). :func:`make_policy` adds
Gaussian action noise (``noise`` = std as a fraction of the half-range), so datasets of mixed
quality (random / medium / expert, as in V-D4RL) come from one expert checkpoint.

Checkpoint interface (the evaluation issue's SAC agents export to it): a folder holding
``policy.json`` with ``{"format": "mmds-policy/1", "class": "package.module:ClassName", ...}``
and whatever weights that class needs. The class provides
``load(path: Path, config: dict, action_space) -> Policy``. A policy folder may come from anyone,
so ``class`` is only ever one of mmds' own policy classes (:data:`BUILTIN`) or one that an installed
package registers in the ``mmds.policies`` entry-point group (by its name or its ``module:Class``
value); any other module is refused before it is imported. ``mmds.policies:LinearPolicy``
(``a = tanh(W s + b)`` on the proprioceptive state, weights in ``policy.safetensors``) is the
built-in example.
"""

from __future__ import annotations

import importlib
import json
from importlib import metadata
from pathlib import Path
from typing import Protocol

import numpy as np

from mmds.errors import MmdsError

POLICY_FORMAT = "mmds-policy/1"


class Policy(Protocol):
    def reset(self, seed: int) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


def n_discrete(action_space) -> int:
    """The number of actions of a ``Discrete`` space (nav ``actions=discrete``), 0 for a ``Box``."""
    return int(getattr(action_space, "n", 0) or 0)


class RandomPolicy:
    """Uniform random actions inside the bounds (a uniformly drawn index for a discrete space)."""

    def __init__(self, action_space):
        self.n = n_discrete(action_space)
        self.low, self.high = getattr(action_space, "low", None), getattr(action_space, "high", None)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        if self.n:
            return np.array([self.rng.integers(self.n)], np.float32)
        return self.rng.uniform(self.low, self.high).astype(np.float32)


class ExpertPolicy:
    """The task's own shortest-path follower (``env.expert_action()``: nav tasks), e.g. with ``--noise``
    for demonstrations of mixed quality."""

    def __init__(self, env):
        if not callable(getattr(env, "expert_action", None)):
            raise MmdsError(f"--policy expert: {getattr(env, 'env_id', 'this task')} has no expert (nav: tasks do)")
        self.env = env

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.asarray(self.env.expert_action(), np.float32).reshape(-1)


class OUPolicy:
    """Temporally correlated random actions: an Ornstein–Uhlenbeck process in the bounds.

    ``x += theta (mu - x) + sigma N(0, 1)`` per step, in units of the half-range, then clipped.
    """

    def __init__(self, action_space, theta: float = 0.15, sigma: float = 0.3):
        if n_discrete(action_space):
            raise MmdsError("--policy ou needs continuous actions: use random or expert for discrete ones")
        self.low, self.high = action_space.low, action_space.high
        self.theta, self.sigma = theta, sigma
        self.rng = np.random.default_rng(0)
        self.x = np.zeros(action_space.shape)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.x = self.rng.uniform(-1.0, 1.0, self.x.shape)

    def act(self, obs: dict) -> np.ndarray:
        self.x = np.clip(self.x + self.theta * -self.x + self.sigma * self.rng.standard_normal(self.x.shape), -1, 1)
        mid, half = (self.high + self.low) / 2, (self.high - self.low) / 2
        return (mid + half * self.x).astype(np.float32)


class NoisyPolicy:
    """Wraps a policy with Gaussian action noise of std ``noise`` x half-range, clipped to bounds; for a
    discrete space ``noise`` is the probability of a uniformly random action instead (epsilon-greedy)."""

    def __init__(self, inner: Policy, action_space, noise: float):
        self.inner, self.noise = inner, noise
        self.n = n_discrete(action_space)
        self.low, self.high = getattr(action_space, "low", None), getattr(action_space, "high", None)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)
        self.rng = np.random.default_rng([seed, 7])

    def act(self, obs: dict) -> np.ndarray:
        a = self.inner.act(obs)
        if self.n:
            return np.array([self.rng.integers(self.n)], np.float32) if self.rng.random() < self.noise else a
        half = (self.high - self.low) / 2
        return np.clip(a + self.noise * half * self.rng.standard_normal(a.shape), self.low, self.high).astype(
            np.float32
        )


class LinearPolicy:
    """``a = tanh(W s + b)`` scaled to the bounds, on the ``state`` observation (a checkpoint example)."""

    def __init__(self, weight: np.ndarray, bias: np.ndarray, action_space):
        self.weight, self.bias = weight, bias
        self.low, self.high = action_space.low, action_space.high

    @classmethod
    def load(cls, path: Path, config: dict, action_space) -> LinearPolicy:
        from safetensors.numpy import load_file

        tensors = load_file(str(path / "policy.safetensors"))
        return cls(tensors["weight"], tensors["bias"], action_space)

    def save(self, path: str | Path) -> Path:
        from safetensors.numpy import save_file

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        save_file({"weight": self.weight, "bias": self.bias}, str(path / "policy.safetensors"))
        (path / "policy.json").write_text(json.dumps({"format": POLICY_FORMAT, "class": "mmds.policies:LinearPolicy",
                                                      "observation": ["state"]}, indent=2))
        return path

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        if "state" not in obs:
            raise MmdsError("this policy reads the 'state' observation: add state to --modalities")
        mid, half = (self.high + self.low) / 2, (self.high - self.low) / 2
        return (mid + half * np.tanh(self.weight @ obs["state"] + self.bias)).astype(np.float32)


def load_checkpoint(path: str | Path, action_space) -> Policy:
    """Load a policy checkpoint folder (see the module docstring)."""
    path = Path(path)
    meta_path = path / "policy.json"
    if not meta_path.is_file():
        raise MmdsError(f"--policy {path}: no policy.json there; use random, ou, or a policy checkpoint folder")
    try:
        config = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise MmdsError(f"--policy {path}: policy.json is not valid JSON ({exc.msg})") from None
    if config.get("format") != POLICY_FORMAT or ":" not in str(config.get("class", "")):
        raise MmdsError(f"--policy {path}: policy.json must have format {POLICY_FORMAT!r} and class 'module:Class'")
    return policy_class(str(config["class"]), path).load(path, config, action_space)


#: the policy classes mmds itself provides (policy.json "class" -> module, class name)
BUILTIN = {"mmds.policies:LinearPolicy": ("mmds.policies", "LinearPolicy"),
           "mmds.finetune.policy:AgentPolicy": ("mmds.finetune.policy", "AgentPolicy")}


def policy_class(spec: str, path: Path) -> type:
    """The class a policy.json names: one of :data:`BUILTIN` or an entry point of the
    ``mmds.policies`` group (its name or its ``module:Class`` value). No other name is ever imported
    (not even another mmds module: importing some, e.g. ``mmds.__main__``, runs code)."""
    eps = {ep.name: ep for ep in metadata.entry_points(group="mmds.policies")}
    eps.update({ep.value.strip(): ep for ep in list(eps.values())})
    try:
        if spec in BUILTIN:
            module_name, class_name = BUILTIN[spec]
            cls = getattr(importlib.import_module(module_name), class_name)
        elif spec in eps:
            cls = eps[spec].load()
        else:
            raise MmdsError(f"--policy {path}: policy.json names class {spec[:80]!r}, which is neither an mmds policy "
                            f"({', '.join(BUILTIN)}) nor registered in the 'mmds.policies' entry-point group: refusing "
                            "to import it")
    except (ImportError, AttributeError):
        raise MmdsError(f"--policy {path}: cannot import {spec[:80]!r}") from None
    if not isinstance(cls, type) or not callable(getattr(cls, "load", None)):
        raise MmdsError(f"--policy {path}: {spec[:80]!r} is not a policy class (it has no load())")
    return cls


def make_policy(spec: str, action_space, noise: float = 0.0, env=None) -> Policy:
    """``random``, ``ou``, ``expert`` (the task's shortest-path follower: needs ``env``) or a checkpoint
    folder, with optional Gaussian ``noise``."""
    if noise < 0:
        raise MmdsError(f"--noise must be >= 0, got {noise}")
    if spec == "random":
        policy: Policy = RandomPolicy(action_space)
    elif spec == "expert":
        policy = ExpertPolicy(env)
    elif spec == "ou":
        policy = OUPolicy(action_space)
    else:
        policy = load_checkpoint(spec, action_space)
    return NoisyPolicy(policy, action_space, noise) if noise > 0 else policy
