"""Evaluation episodes in lockstep: N environments step together, and each step runs the encoder and
the policy once on the batch of those still running (finished episodes drop out of the batch).

Today's alternative, one episode after another with a batch of one per step, spends most of a short
``mmds eval`` in per-call overheads of the encoder (a conv4 forward at batch 1 costs about what a
batch of 5 does on 2 cores). Each episode keeps its own environment, reset with the seed the
sequential loop gave it, and its own frame stack and recurrent state, so the episodes are the same;
the encoder's output differs from the batch-of-one output only by float rounding where the
convolution algorithm depends on the batch size (conv4: up to 4e-6; the features, hence the
actions, are otherwise identical). Frozen encoders run folded (:func:`mmds.encoders.fold`: spectral
norm computed once) with intra-op threads fitted to the batch (:func:`inference_threads`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence

import numpy as np
import torch

from mmds.finetune.observe import ObservationPipe, Source, blind_features, to_inputs


class BatchPipes:
    """The frame stacks of N environments and their batched agent input."""

    def __init__(self, source: Source, n: int, encoder: torch.nn.Module | None, finetune: bool, device):
        self.source, self.encoder, self.finetune, self.device = source, encoder, finetune, device
        self.pipes = [ObservationPipe(source) for _ in range(n)]
        self.rows: list[np.ndarray | None] = [None] * n  # state / blind features per environment

    def observe(self, i: int, obs: dict, first: bool) -> None:
        """Environment ``i``'s observation ``obs`` (``first``: its episode's first)."""
        kind = self.source.kind
        if kind == "state":
            self.rows[i] = np.asarray(obs["state"], np.float32)
        elif kind == "blind":
            self.rows[i] = blind_features(obs)
        elif first:
            self.pipes[i].reset(obs)
        else:
            self.pipes[i].push(obs)

    def inputs(self, idx: Sequence[int]):
        """The agent's input for environments ``idx``: features (B, F), or encoder inputs when the agent
        holds the encoder (fine-tuning)."""
        if self.source.kind in ("state", "blind"):
            return torch.from_numpy(np.stack([self.rows[i] for i in idx])).to(self.device)
        cur = [self.pipes[i].current() for i in idx]
        x = to_inputs({k: np.stack([c[k] for c in cur]) for k in cur[0]}, self.device)
        if self.finetune:
            return x
        with torch.no_grad():
            return self.encoder(x).float()


def lockstep_episodes(envs: Sequence, seeds: Sequence[int], pipes: BatchPipes, agent,
                      env_action: Callable[[np.ndarray], np.ndarray], recurrent: bool = False
                      ) -> tuple[list[float], list[dict]]:
    """One deterministic episode in each of ``envs`` (reset with ``seeds``), stepped together; returns
    the episodes' returns and final infos, in the order of ``envs``."""
    n = len(envs)
    for i, (env, s) in enumerate(zip(envs, seeds)):
        pipes.observe(i, env.reset(seed=int(s))[0], True)
    returns, finals, active = [0.0] * n, [{} for _ in range(n)], list(range(n))
    state = agent.initial_state(n) if recurrent else None
    with inference_threads(n):
        while active:
            x = pipes.inputs(active)
            with torch.no_grad():
                if recurrent:
                    a, _, _, new = agent.act(x, deterministic=True, state=state[active])
                    state[active] = new
                else:
                    a = agent.act(x, deterministic=True)
            a = (a[0] if isinstance(a, tuple) else a).cpu().numpy()  # PPO: (action, log pi, value, state)
            still = []
            for k, i in enumerate(active):
                obs, r, term, trunc, info = envs[i].step(env_action(a[k]))
                returns[i] += float(r)
                if term or trunc:
                    finals[i] = info
                else:
                    pipes.observe(i, obs, False)
                    still.append(i)
            active = still
    return returns, finals


def inference_encoder(encoder: torch.nn.Module | None) -> torch.nn.Module | None:
    """A frozen encoder as it runs at inference: folded (:func:`mmds.encoders.fold`), inside its
    goal wrapper on nav tasks; an encoder mmds did not build is only put in eval mode."""
    from mmds.encoders import fold
    from mmds.finetune.observe import GoalConcat

    if encoder is None:
        return None
    if isinstance(encoder, GoalConcat):
        return GoalConcat(inference_encoder(encoder.inner))
    cfg = getattr(encoder, "mmds_config", None)
    return fold(encoder) if isinstance(cfg, dict) and "arch" in cfg else encoder.eval()


#: intra-op threads for an inference batch of up to this many frames: 1 (OpenMP's fork-join and
#: spin-waits cost more than a second core gives at small batches; measured on the 2-vCPU VM, see
#: benchmarks/bench_eval_loop.py)
SINGLE_THREAD_BATCH = 4


@contextlib.contextmanager
def inference_threads(batch: int):
    """torch's intra-op threads fitted to an inference batch of ``batch`` frames for the block."""
    before = torch.get_num_threads()
    want = 1 if batch <= SINGLE_THREAD_BATCH else before
    if want != before:
        torch.set_num_threads(want)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
