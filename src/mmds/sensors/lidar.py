"""A spinning multi-beam LiDAR, ray-cast with MuJoCo's ``mj_multiRay`` from the simulated state.

Geometry (sensor frame = the mount site's frame; x forward, y left, z up, as ROS' REP 103):
``channels`` beams at elevations spread evenly over ``elevation`` (degrees, lowest first), each
sampled at ``points_per_revolution`` azimuths a revolution, azimuth 0 along +x, counter-clockwise.
Beam (c, j) points along ``(cos e_c cos a_j, cos e_c sin a_j, sin e_c)``.

Timing follows CARLA's ray-cast LiDAR: in a frame interval ``dt`` the head turns by
``2 pi * rotation_hz * dt`` (at most one revolution: a faster head gives the latest full
revolution), continuing from where the last frame ended. The interval's sector is split into slices
cast at the physics substeps of the interval, in order, so a moving platform shows the motion
distortion of a real spinning sensor (points are in the sensor frame at their own capture time,
uncompensated, as drivers publish them); ``distortion=False`` casts every beam at the frame instant.

Returns: rays that hit nothing within ``range_m`` are dropped (the scan keeps the count of beams
cast). Range noise is Gaussian (``range_noise`` m, standard deviation); ``dropout`` loses each return
with that probability. Intensity (documented model, in [0, 1]): ``rho * |cos theta|``, where
``theta`` is the angle between the beam and the surface normal and ``rho`` the surface's albedo,
the ITU-R 601 luma of the geom's colour (its material's if it has one), at least 0.05: a Lambertian
return, range-compensated as most drivers report it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from mmds.errors import MmdsError


@dataclass(frozen=True)
class LidarConfig:
    """The sensor (see the module docstring). Units: degrees, metres, Hz."""

    channels: int = 16
    elevation: tuple[float, float] = (-15.0, 15.0)
    points_per_revolution: int = 1800  # per channel
    range_m: float = 100.0
    rotation_hz: float = 10.0
    range_noise: float = 0.0
    dropout: float = 0.0
    distortion: bool = True

    def check(self) -> LidarConfig:
        lo, hi = self.elevation
        if not 1 <= self.channels <= 256:
            raise MmdsError(f"lidar channels must be 1 to 256, got {self.channels}")
        if not -90.0 <= lo <= hi <= 90.0 or (self.channels > 1 and lo == hi):
            raise MmdsError(f"lidar elevation must be two angles -90 <= low < high <= 90 degrees, got {lo}, {hi}")
        if not 1 <= self.points_per_revolution <= 100_000:
            raise MmdsError(f"lidar points_per_revolution must be 1 to 100000, got {self.points_per_revolution}")
        for name in ("range_m", "rotation_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise MmdsError(f"lidar {name} must be positive and finite, got {v}")
        if not (math.isfinite(self.range_noise) and self.range_noise >= 0):
            raise MmdsError(f"lidar range_noise must be >= 0 m, got {self.range_noise}")
        if not 0.0 <= self.dropout < 1.0:
            raise MmdsError(f"lidar dropout must be in [0, 1), got {self.dropout}")
        return self

    @property
    def rays_per_revolution(self) -> int:
        return self.channels * self.points_per_revolution


#: ``carla-64``: the configuration of DMR's released CARLA environment (64 channels, 100 m, 250,000
#: points/s at 20 Hz: 12,500 a revolution, 195 per channel; CARLA's default field of view +10 / -30
#: degrees); ``vlp16``: Velodyne VLP-16 (16 channels, +-15 degrees, 0.2 degree steps at 10 Hz, 100 m).
PRESETS = {
    "carla-64": LidarConfig(channels=64, elevation=(-30.0, 10.0), points_per_revolution=195, range_m=100.0,
                            rotation_hz=20.0),
    "vlp16": LidarConfig(channels=16, elevation=(-15.0, 15.0), points_per_revolution=1800, range_m=100.0,
                         rotation_hz=10.0),
}


def lidar_config(preset: str = "vlp16", **overrides) -> LidarConfig:
    if preset not in PRESETS:
        raise MmdsError(f"unknown lidar preset {preset!r}: choose one of {', '.join(PRESETS)}")
    return replace(PRESETS[preset], **overrides).check()


def beam_directions(cfg: LidarConfig) -> np.ndarray:
    """Unit directions in the sensor frame, ``(points_per_revolution, channels, 3)`` float64 (azimuth-major:
    a slice of consecutive azimuths is one contiguous block)."""
    lo, hi = np.radians(cfg.elevation)
    el = np.linspace(lo, hi, cfg.channels) if cfg.channels > 1 else np.array([(lo + hi) / 2])
    az = 2 * np.pi * np.arange(cfg.points_per_revolution) / cfg.points_per_revolution
    ce, se = np.cos(el), np.sin(el)
    d = np.empty((len(az), len(el), 3))
    d[..., 0] = np.cos(az)[:, None] * ce[None]
    d[..., 1] = np.sin(az)[:, None] * ce[None]
    d[..., 2] = se[None]
    return d


@dataclass
class Scan:
    """One frame's returns: ``points`` (N, 4) float32 x, y, z (m, sensor frame), intensity; ``cast``: beams cast."""

    points: np.ndarray
    cast: int


class Lidar:
    """One LiDAR on a MuJoCo site. Per frame: :meth:`substep` after each physics substep of the frame
    interval (``k`` of ``substeps``), then :meth:`scan` at the frame instant."""

    def __init__(self, model: mujoco.MjModel, site: int, cfg: LidarConfig, fps: float, substeps: int,
                 seed: int = 0):
        self.model, self.site, self.cfg = model, int(site), cfg.check()
        self.body = int(model.site_bodyid[self.site])  # the mount's own geoms never return
        self.fps, self.substeps = float(fps), max(1, int(substeps))
        self.dirs = beam_directions(cfg)
        self.rho = _albedo(model)
        self._rng = np.random.default_rng(seed)
        self._geom = np.empty(cfg.rays_per_revolution, np.int32)
        self._dist = np.empty(cfg.rays_per_revolution, np.float64)
        self._normal = np.empty(cfg.rays_per_revolution * 3, np.float64)
        self.reset()

    @property
    def azimuths_per_frame(self) -> int:
        """Azimuth steps swept in one frame interval (CARLA: rotation_hz / fps of a revolution, at most one)."""
        return max(1, min(self.cfg.points_per_revolution,
                          round(self.cfg.points_per_revolution * self.cfg.rotation_hz / self.fps)))

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._phase = 0  # next azimuth index
        self._parts: list[np.ndarray] = []
        self._cast = 0
        self._done = 0  # azimuths of this frame cast so far

    def substep(self, data: mujoco.MjData, k: int) -> None:
        """After physics substep ``k`` (0-based) of the frame interval: cast its slice of the sector."""
        if not self.cfg.distortion:
            return
        n = self.azimuths_per_frame
        upto = (n * (k + 1)) // self.substeps
        if upto > self._done:
            self._cast_slice(data, upto - self._done)

    def scan(self, data: mujoco.MjData) -> Scan:
        """At the frame instant: cast what is left of the frame's sector; the frame's returns."""
        left = self.azimuths_per_frame - self._done
        if left > 0:
            self._cast_slice(data, left)
        pts = np.concatenate(self._parts) if self._parts else np.zeros((0, 4), np.float32)
        out = Scan(pts, self._cast)
        self._parts, self._cast, self._done = [], 0, 0
        return out

    # ---- casting -------------------------------------------------------------------------------
    def _cast_slice(self, data: mujoco.MjData, n_az: int) -> None:
        P = self.cfg.points_per_revolution
        idx = (self._phase + np.arange(n_az)) % P
        self._phase = int((self._phase + n_az) % P)
        self._done += n_az
        self._parts.append(self.cast(data, self.dirs[idx].reshape(-1, 3)))
        self._cast += n_az * self.cfg.channels

    def cast(self, data: mujoco.MjData, dirs: np.ndarray) -> np.ndarray:
        """Cast sensor-frame unit directions ``(n, 3)`` from the site now: the returns ``(m, 4)`` float32."""
        n = len(dirs)
        rot = data.site_xmat[self.site].reshape(3, 3)  # sensor axes in world coordinates (columns)
        world = np.ascontiguousarray(dirs @ rot.T).reshape(-1)
        geom, dist, normal = self._geom[:n], self._dist[:n], self._normal[: 3 * n]
        mujoco.mj_multiRay(self.model, data, data.site_xpos[self.site], world, None, 1, self.body, geom, dist,
                           normal, n, self.cfg.range_m)
        hit = (geom >= 0) & (dist >= 0) & (dist <= self.cfg.range_m)
        if self.cfg.dropout > 0:
            hit &= self._rng.random(n) >= self.cfg.dropout
        r = dist[hit]
        if self.cfg.range_noise > 0:
            r = np.clip(r + self._rng.normal(0.0, self.cfg.range_noise, len(r)), 0.0, None)
        cos = np.abs(np.einsum("ij,ij->i", normal.reshape(n, 3)[hit], world.reshape(n, 3)[hit]))
        out = np.empty((len(r), 4), np.float32)
        out[:, :3] = dirs[hit] * r[:, None]
        out[:, 3] = self.rho[geom[hit]] * cos
        return out


def _albedo(model: mujoco.MjModel) -> np.ndarray:
    """Per geom: the ITU-R 601 luma of its colour (its material's where it has one), at least 0.05."""
    rgba = model.geom_rgba.copy()
    mat = model.geom_matid
    has = mat >= 0
    rgba[has] = model.mat_rgba[mat[has]]
    luma = 0.299 * rgba[:, 0] + 0.587 * rgba[:, 1] + 0.114 * rgba[:, 2]
    return np.clip(luma, 0.05, 1.0).astype(np.float32)
