"""Aligning asynchronous bag streams to a fixed frame rate (all times int64 nanoseconds).

- Frame times: ``t_k = t_0 + round(k * 1e9 / fps)`` from the episode's start ``t_0`` to its end.
- Images: previous-sample hold — frame ``k`` shows the latest sample with ``t <= t_k + tol``
  (``tol`` = 1% of a frame absorbs clock jitter of samples taken at the frame times); the
  alignment error is the sample's age ``t_k - t``.
- Low-dimensional signals: linear interpolation between the samples around ``t_k`` (a sample
  within ``tol`` of ``t_k`` is used as it is; error: the distance to the nearest sample), or
  hold (commands: the last one holds until the next).
- Events: windowing — events with ``t`` in ``(t_{k-1}, t_k]`` belong to frame ``k`` (frame 0:
  ``(t_0 - 1/fps, t_0]``), exactly the sidecar convention of :mod:`mmds.datasets.sidecar`; events
  outside every window are dropped and counted.
"""

from __future__ import annotations

import numpy as np


def frame_period_ns(fps: float) -> float:
    return 1e9 / fps


def frame_count(t0: int, t_end: int, fps: float, cover: bool = False) -> int:
    """How many frames :func:`frame_times` lays out over ``[t0, t_end]`` (ns) at ``fps`` (Hz),
    computed without allocating them (check it against a cap first)."""
    span = max(t_end - t0, 0) / frame_period_ns(fps)
    return max(int(np.ceil(span - 1e-9) if cover else np.floor(span + 1e-9)) + 1, 1)


def frame_times(t0: int, t_end: int, fps: float, cover: bool = False) -> np.ndarray:
    """``(K,) int64`` frame times from ``t0`` while ``t_k <= t_end`` (at least one frame); with
    ``cover``, one more frame where needed so that ``t_{K-1} >= t_end`` (every event gets a window)."""
    n = frame_count(t0, t_end, fps, cover)
    return t0 + np.round(np.arange(n) * frame_period_ns(fps)).astype(np.int64)


def tolerance_ns(fps: float) -> int:
    return int(frame_period_ns(fps) // 100)


def hold(sample_t: np.ndarray, frame_t: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(index into sorted ``sample_t`` per frame, age ns per frame); index -1 where no sample yet."""
    idx = np.searchsorted(sample_t, frame_t + tol_ns, side="right") - 1
    age = np.where(idx >= 0, frame_t - sample_t[np.maximum(idx, 0)], 0)
    return idx, np.maximum(age, 0)


def interpolate(sample_t: np.ndarray, values: np.ndarray, frame_t: np.ndarray,
                tol_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(values ``(K, D)`` at the frame times, distance ns to the nearest sample ``(K,)``).

    ``sample_t`` sorted ``(N,)``, ``values (N, D)``; outside the samples the end values hold; a
    sample within ``tol_ns`` of a frame time is taken as it is (no blend with its neighbour).
    """
    x = (sample_t - sample_t[0]).astype(np.float64)
    xf = (frame_t - sample_t[0]).astype(np.float64)
    out = np.stack([np.interp(xf, x, values[:, d]) for d in range(values.shape[1])], axis=1) if values.shape[1] \
        else np.zeros((len(frame_t), 0))
    right = np.clip(np.searchsorted(sample_t, frame_t, side="left"), 0, len(sample_t) - 1)
    left = np.clip(right - 1, 0, len(sample_t) - 1)
    d_left, d_right = np.abs(frame_t - sample_t[left]), np.abs(sample_t[right] - frame_t)
    gap = np.minimum(d_left, d_right)
    near = np.where(d_left <= d_right, left, right)
    snap = gap <= tol_ns
    out[snap] = values[near[snap]]
    return out, gap


def window(event_t: np.ndarray, frame_t: np.ndarray, fps: float) -> np.ndarray:
    """Frame index per event (``(N,) int64``; -1 outside ``(t_0 - 1/fps, t_{K-1}]``)."""
    k = np.searchsorted(frame_t, event_t, side="left")
    first = frame_t[0] - frame_period_ns(fps)
    return np.where((event_t > first) & (k < len(frame_t)), k, -1)


def split_at_gaps(times: np.ndarray, gap_ns: float) -> list[tuple[int, int]]:
    """``[(start_ns, end_ns)]`` of the runs of sorted ``times`` without a gap longer than ``gap_ns``."""
    if len(times) == 0:
        return []
    cuts = np.flatnonzero(np.diff(times) > gap_ns)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [len(times) - 1]])
    return [(int(times[a]), int(times[b])) for a, b in zip(starts, ends, strict=True)]


def merge_runs(runs: list[tuple[int, int]], gap_ns: float) -> list[tuple[int, int]]:
    """Join ``[(start_ns, end_ns)]`` runs (of several streams, any order) that overlap or lie at most
    ``gap_ns`` apart: the same segments as :func:`split_at_gaps` of all their samples merged, without
    merging the samples (each stream's runs come from its own sorted times)."""
    out: list[list[int]] = []
    for a, b in sorted(runs):
        if out and a - out[-1][1] <= gap_ns:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def error_stats(err_ns: np.ndarray) -> dict:
    """Mean / max alignment error in milliseconds."""
    if len(err_ns) == 0:
        return {"mean_ms": 0.0, "max_ms": 0.0}
    e = np.asarray(err_ns, np.float64) / 1e6
    return {"mean_ms": round(float(e.mean()), 3), "max_ms": round(float(e.max()), 3)}
