"""ESIM-style event-camera simulator working on rendered linear intensity.

Model (Rebecq et al., ESIM, CoRL 2018; CARLA's DVS sensor uses the same one):

* every pixel tracks the log intensity ``L = log(eps + I)`` of the *linear* intensity ``I``
  (relative radiance, 1.0 = a white surface under the stock light; not clipped at 1);
* between two samples ``L`` is taken to vary linearly in time; each time it moves one
  contrast threshold ``C+`` (up) or ``C-`` (down) away from the pixel's reference level, an
  event of polarity +1 / -1 is emitted at the linearly interpolated crossing time and the
  reference moves by one threshold;
* thresholds are drawn once per pixel, ``C ~ N(C, sigma)``, clipped below at ``min_threshold``
  (fixed-pattern noise of a real sensor);
* refractory period: a crossing less than ``refractory_ns`` after the pixel's previous event
  is not emitted (the reference still moves, so no burst follows);
* noise: shot noise (background activity, uniform in time, random polarity, Hz per pixel),
  leak (the reference drifts down at ``leak_rate_hz`` thresholds per second, giving ON
  events in static scenes) and hot pixels (a fixed fraction firing ON events at a high rate).

Raw events are a NumPy structured array with fields ``x`` (uint16, column), ``y`` (uint16,
row), ``t_ns`` (int64, simulation time in nanoseconds) and ``p`` (int8, +1 / -1), sorted by
time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from mmds.config import from_dict
from mmds.errors import MmdsError, choose

EVENT_DTYPE = np.dtype([("x", np.uint16), ("y", np.uint16), ("t_ns", np.int64), ("p", np.int8)])


@dataclass(frozen=True)
class EventConfig:
    """Parameters of the event sensor. Thresholds are in log-intensity units."""

    pos_threshold: float = 0.3
    neg_threshold: float = 0.3
    sigma: float = 0.0  # std of the per-pixel thresholds (log units)
    min_threshold: float = 0.01  # floor for drawn thresholds (log units)
    refractory_ns: int = 0
    log_eps: float = 1e-3  # L = log(eps + I)
    shot_noise_hz: float = 0.0  # background-activity events per pixel per second
    leak_rate_hz: float = 0.0  # reference drift in thresholds per second
    hot_pixel_fraction: float = 0.0
    hot_pixel_hz: float = 0.0  # ON-event rate of each hot pixel

    def validate(self) -> EventConfig:
        """Return self, or raise MmdsError naming the bad parameter."""
        for name in ("pos_threshold", "neg_threshold", "min_threshold", "log_eps"):
            if not getattr(self, name) > 0:
                raise MmdsError(f"event parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("sigma", "refractory_ns", "shot_noise_hz", "leak_rate_hz", "hot_pixel_hz"):
            if getattr(self, name) < 0:
                raise MmdsError(f"event parameter {name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.hot_pixel_fraction <= 1:
            raise MmdsError(f"event parameter hot_pixel_fraction must be in [0, 1], got {self.hot_pixel_fraction}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


#: Presets. ``carla-default``: CARLA's DVS defaults. ``ddm`` / ``ddm-midnight``: the event
#: settings of the DDM paper (Table A6: thresholds 0.1, or 0.2 at midnight, sigma 0.2).
EVENT_PRESETS: dict[str, EventConfig] = {
    "carla-default": EventConfig(pos_threshold=0.3, neg_threshold=0.3, sigma=0.0, refractory_ns=0),
    "ddm": EventConfig(pos_threshold=0.1, neg_threshold=0.1, sigma=0.2),
    "ddm-midnight": EventConfig(pos_threshold=0.2, neg_threshold=0.2, sigma=0.2),
    "ideal": EventConfig(pos_threshold=0.2, neg_threshold=0.2),
    "noisy": EventConfig(
        pos_threshold=0.2,
        neg_threshold=0.2,
        sigma=0.03,
        refractory_ns=1_000_000,
        shot_noise_hz=1.0,
        leak_rate_hz=0.1,
        hot_pixel_fraction=1e-3,
        hot_pixel_hz=50.0,
    ),
}


def event_config(spec: str | EventConfig | dict | None, **overrides) -> EventConfig:
    """Resolve a preset name, a dict of fields or a config, then apply ``overrides``."""
    if spec is None:
        spec = "carla-default"
    if isinstance(spec, str):
        if spec not in EVENT_PRESETS:
            raise choose("event preset", spec, list(EVENT_PRESETS))
        cfg = EVENT_PRESETS[spec]
    elif isinstance(spec, dict):  # every key known, every value of its type: one line otherwise
        cfg = from_dict(EventConfig, spec, "events", check=False, label="the event simulator")
    else:
        cfg = spec
    return replace(cfg, **overrides).validate() if overrides else cfg.validate()


def empty_events() -> np.ndarray:
    return np.zeros(0, dtype=EVENT_DTYPE)


def luminance(linear_rgb: np.ndarray) -> np.ndarray:
    """Linear RGB (H, W, 3) -> linear luminance (H, W) with Rec. 709 weights."""
    return linear_rgb @ np.array([0.2126, 0.7152, 0.0722], dtype=linear_rgb.dtype)


class EventSimulator:
    """Per-pixel event generation for one camera of ``height`` x ``width`` pixels.

    Call :meth:`reset` with the first intensity image, then :meth:`step` with each new
    image and its time; every call returns the events since the previous sample.
    """

    def __init__(self, height: int, width: int, config: EventConfig | str | None = None, seed: int = 0):
        self.config = event_config(config)
        self.height, self.width = int(height), int(width)
        self._rng = np.random.default_rng(seed)
        c = self.config
        shape = (self.height, self.width)
        # Fixed-pattern threshold noise, drawn once per sensor.
        self.pos_thr = np.maximum(c.pos_threshold + c.sigma * self._rng.standard_normal(shape), c.min_threshold)
        self.neg_thr = np.maximum(c.neg_threshold + c.sigma * self._rng.standard_normal(shape), c.min_threshold)
        n_hot = int(round(c.hot_pixel_fraction * self.height * self.width))
        self.hot_pixels = self._rng.choice(self.height * self.width, size=n_hot, replace=False)
        self._ref: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._t_prev = 0
        self._last_t = np.full(shape, np.iinfo(np.int64).min // 2, dtype=np.int64)

    def log_intensity(self, intensity: np.ndarray) -> np.ndarray:
        return np.log(self.config.log_eps + np.asarray(intensity, dtype=np.float64))

    def reset(self, intensity: np.ndarray, t_ns: int) -> np.ndarray:
        """Start from ``intensity`` (H, W, linear) at ``t_ns``; returns no events."""
        if intensity.shape != (self.height, self.width):
            raise ValueError(f"intensity shape {intensity.shape} != sensor {(self.height, self.width)}")
        self._ref = self.log_intensity(intensity)
        self._prev = self._ref.copy()
        self._t_prev = int(t_ns)
        self._last_t.fill(np.iinfo(np.int64).min // 2)
        return empty_events()

    def step(self, intensity: np.ndarray, t_ns: int) -> np.ndarray:
        """Events between the previous sample and ``intensity`` at ``t_ns`` (sorted by time)."""
        if self._ref is None:
            return self.reset(intensity, t_ns)
        t_new = int(t_ns)
        dt = t_new - self._t_prev
        if dt <= 0:
            raise ValueError(f"event samples must move forward in time ({self._t_prev} -> {t_new} ns)")
        c = self.config
        new = self.log_intensity(intensity)
        if c.leak_rate_hz > 0:
            self._ref -= self.pos_thr * (c.leak_rate_hz * dt * 1e-9)
        parts = [self._crossings(new, dt)] + self._noise(dt)
        self._prev = new
        self._t_prev = t_new
        events = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return events[np.argsort(events["t_ns"], kind="stable")]

    def _crossings(self, new: np.ndarray, dt: int) -> np.ndarray:
        """Threshold crossings of both polarities since the previous sample; moves the reference."""
        ref = self._ref
        diff = new - ref
        idx = np.flatnonzero((diff >= self.pos_thr) | (diff <= -self.neg_thr))
        if idx.size == 0:
            return empty_events()
        d = diff.ravel()[idx]
        sign = np.where(d > 0, 1, -1).astype(np.int8)
        thr = np.where(d > 0, self.pos_thr.ravel()[idx], self.neg_thr.ravel()[idx])
        counts = np.floor(np.abs(d) / thr).astype(np.int64)
        p_prev, p_ref = self._prev.ravel()[idx], ref.ravel()[idx]
        slope = new.ravel()[idx] - p_prev
        step = sign * thr  # signed level spacing
        last_t = self._last_t.ravel()[idx]
        refractory = self.config.refractory_ns
        out_idx, out_t, out_p = [], [], []
        for k in range(1, int(counts.max()) + 1):
            level = p_ref + k * step
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where(slope != 0, (level - p_prev) / slope, 1.0)
            t = self._t_prev + np.rint(np.clip(frac, 0.0, 1.0) * dt).astype(np.int64)
            ok = (counts >= k) & (t - last_t >= refractory)
            last_t = np.where(ok, t, last_t)
            out_idx.append(idx[ok])
            out_t.append(t[ok])
            out_p.append(sign[ok])
        self._last_t.ravel()[idx] = last_t
        ref.ravel()[idx] = p_ref + counts * step
        flat = np.concatenate(out_idx)
        e = np.empty(flat.size, dtype=EVENT_DTYPE)
        e["y"], e["x"] = np.divmod(flat, self.width)
        e["t_ns"], e["p"] = np.concatenate(out_t), np.concatenate(out_p)
        return e

    def _noise(self, dt: int) -> list[np.ndarray]:
        c, rng, npx = self.config, self._rng, self.height * self.width
        parts = []
        if c.shot_noise_hz > 0:
            k = rng.poisson(c.shot_noise_hz * dt * 1e-9 * npx)
            idx = rng.integers(0, npx, size=k)
            parts.append(self._make(idx, rng.integers(0, dt, size=k), rng.choice([-1, 1], size=k)))
        if self.hot_pixels.size and c.hot_pixel_hz > 0:
            per = rng.poisson(c.hot_pixel_hz * dt * 1e-9, size=self.hot_pixels.size)
            idx = np.repeat(self.hot_pixels, per)
            parts.append(self._make(idx, rng.integers(0, dt, size=idx.size), np.ones(idx.size)))
        return parts

    def _make(self, flat_idx: np.ndarray, t_off: np.ndarray, p: np.ndarray) -> np.ndarray:
        e = np.empty(flat_idx.size, dtype=EVENT_DTYPE)
        e["y"], e["x"] = np.divmod(flat_idx, self.width)
        e["t_ns"] = self._t_prev + t_off
        e["p"] = p
        return e
