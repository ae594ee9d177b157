"""Bird's-eye-view (BEV) images of LiDAR points, as the seeds' CARLA experiments feed them to encoders.

The grid covers ``extent`` = (x_min, x_max, y_min, y_max) metres of the sensor frame (x forward,
y left) in square cells of ``cell`` metres; image row 0 is the far edge ahead (x_max), column 0
the left edge (y_max), so "up" in the image is forward, as in a top-down map. Channels, in the
order asked (each float32 in [0, 1], 0 in an empty cell):

* ``occupancy``: 1 where a cell holds at least one point (DMR's one-channel ``LiDAR-BEV``);
* ``max_height``: the highest point's z, mapped linearly from ``z_range`` to [0, 1] (clipped);
* ``density``: ``min(1, log(1 + n) / log(64))`` for n points in the cell (MV3D's normalisation);
* ``intensity``: the highest point's intensity.

Points outside the extent or ``z_range`` are left out of every channel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmds.errors import MmdsError

BEV_CHANNELS = ("occupancy", "max_height", "density", "intensity")
MAX_BEV_SIDE = 4096  # cells a side


@dataclass(frozen=True)
class BevConfig:
    extent: tuple[float, float, float, float] = (-32.0, 32.0, -32.0, 32.0)
    cell: float = 0.5
    channels: tuple[str, ...] = ("occupancy",)
    z_range: tuple[float, float] = (-3.0, 3.0)

    def check(self) -> BevConfig:
        x0, x1, y0, y1 = self.extent
        if not all(math.isfinite(v) for v in (*self.extent, self.cell, *self.z_range)):
            raise MmdsError("lidar BEV extent, cell and z_range must be finite numbers")
        if not (x0 < x1 and y0 < y1 and self.cell > 0 and self.z_range[0] < self.z_range[1]):
            raise MmdsError(f"lidar BEV: extent must be x_min < x_max, y_min < y_max, cell > 0 and z_range low < "
                            f"high (got extent {self.extent}, cell {self.cell}, z_range {self.z_range})")
        h, w = self.shape
        if not (1 <= h <= MAX_BEV_SIDE and 1 <= w <= MAX_BEV_SIDE):
            raise MmdsError(f"lidar BEV of {h}x{w} cells: at most {MAX_BEV_SIDE} a side (a larger --cell?)")
        bad = [c for c in self.channels if c not in BEV_CHANNELS]
        if bad or not self.channels or len(set(self.channels)) != len(self.channels):
            raise MmdsError(f"lidar BEV channels must be distinct names among {', '.join(BEV_CHANNELS)}, got "
                            f"{','.join(self.channels) or 'none'}")
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) cells: H along x (forward), W along y."""
        x0, x1, y0, y1 = self.extent
        return round((x1 - x0) / self.cell), round((y1 - y0) / self.cell)


def bev_image(points: np.ndarray, cfg: BevConfig) -> np.ndarray:
    """``points`` (N, 4) x, y, z, intensity (sensor frame) -> (len(cfg.channels), H, W) float32."""
    H, W = cfg.shape
    x0, x1, y0, y1 = cfg.extent
    z0, z1 = cfg.z_range
    p = np.asarray(points, np.float64).reshape(-1, 4)
    row = np.floor((x1 - p[:, 0]) / cfg.cell).astype(np.int64)
    col = np.floor((y1 - p[:, 1]) / cfg.cell).astype(np.int64)
    keep = (row >= 0) & (row < H) & (col >= 0) & (col < W) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
    cells, p = row[keep] * W + col[keep], p[keep]
    out = np.zeros((len(cfg.channels), H * W), np.float32)
    if len(cells) == 0:
        return out.reshape(-1, H, W)
    count = np.bincount(cells, minlength=H * W)
    order = np.lexsort((p[:, 2], cells))  # by cell, then height: each cell's last point is its highest
    last = np.ones(len(order), bool)
    last[:-1] = cells[order][1:] != cells[order][:-1]
    top, top_cells = order[last], cells[order][last]
    for i, ch in enumerate(cfg.channels):
        if ch == "occupancy":
            out[i] = count > 0
        elif ch == "density":
            out[i] = np.minimum(1.0, np.log1p(count) / np.log(64.0))
        elif ch == "max_height":
            out[i, top_cells] = (p[top, 2] - z0) / (z1 - z0)
        else:  # intensity of the highest point
            out[i, top_cells] = np.clip(p[top, 3], 0.0, 1.0)
    return out.reshape(-1, H, W)
