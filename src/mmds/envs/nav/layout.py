"""Procedural indoor layouts for ``nav:pointgoal``: a layout is a pure function of its seed.

A :class:`Layout` is an arena (default 14 m x 8 m, Depth Matters Table 2) with outer walls, one or
two partition walls with doorways (rooms) or a corridor (two parallel walls with openings), box
and cylinder obstacles, and colours / floor and wall textures. Its occupancy grid (0.1 m cells,
True = blocked) rasterises every wall and obstacle; :meth:`Layout.free` inflates it by the robot's
radius (the configuration space the robot centre moves in), on which shortest paths (SPL, the
expert) are computed with SciPy's Dijkstra over the 8-connected grid.

Two disjoint layout sets (:data:`LAYOUT_SETS`): ``train`` (4 seeds, as A2C's 4 RoboTHOR training
scenes, rooms and a corridor) and ``test`` (1000 other seeds, never used for training).

Coordinates: metres, x along the arena's width, y along its depth, origin at the arena's centre;
grid cell (row i, column j) covers y in [y0 + i r, y0 + (i+1) r), x likewise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from mmds.errors import MmdsError, choose

RESOLUTION = 0.1  # m per grid cell
ROBOT_RADIUS = 0.2  # m (the robot of mmds.envs.nav.model)
CLEARANCE = 0.05  # m beyond the robot's radius kept free (start / goal cells, connectivity)
WALL_T = 0.1  # wall half-thickness is WALL_T / 2
WALL_H = 2.0  # m
DOOR = (1.1, 1.6)  # doorway width range (m)
#: layout seeds of each set, disjoint by construction: train = 3 room layouts and 1 corridor (seeds 0, 1, 2, 5:
#: both kinds the test set has, about its 7 : 3 mix), test = 1_000_000 + 0..999
LAYOUT_SETS = {"train": (0, 1, 2, 5), "test": tuple(range(1_000_000, 1_001_000))}
WALL_COLOURS = ((0.82, 0.80, 0.74), (0.62, 0.70, 0.78), (0.78, 0.66, 0.58), (0.70, 0.74, 0.64), (0.9, 0.9, 0.9))
FLOOR_COLOURS = ((0.55, 0.45, 0.35), (0.40, 0.42, 0.45), (0.62, 0.58, 0.50), (0.35, 0.40, 0.32))
N_FLOOR_TEXTURES, N_WALL_TEXTURES = 3, 2


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre (x, y), half extents (hx, hy), RGB colour."""

    x: float
    y: float
    hx: float
    hy: float
    rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder: centre (x, y), radius r, RGB colour."""

    x: float
    y: float
    r: float
    rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class Layout:
    """One generated layout (see the module docstring)."""

    seed: int
    width: float
    depth: float
    walls: tuple[Box, ...]
    boxes: tuple[Box, ...]
    cylinders: tuple[Cylinder, ...]
    floor_rgb: tuple[float, float, float]
    floor_texture: int  # index into the model's floor textures
    wall_texture: int
    kind: str  # rooms | corridor | room (no interior walls)
    doors: tuple[tuple[float, float], ...] = field(default=())  # doorway centres (x, y)

    @property
    def shape(self) -> tuple[int, int]:
        """Grid (rows, columns)."""
        return int(round(self.depth / RESOLUTION)), int(round(self.width / RESOLUTION))

    @cached_property
    def occupancy(self) -> np.ndarray:
        """(rows, columns) bool, True where a wall or obstacle stands."""
        rows, cols = self.shape
        ys = -self.depth / 2 + (np.arange(rows) + 0.5) * RESOLUTION
        xs = -self.width / 2 + (np.arange(cols) + 0.5) * RESOLUTION
        X, Y = np.meshgrid(xs, ys)
        occ = np.zeros((rows, cols), bool)
        for b in (*self.walls, *self.boxes):
            occ |= (np.abs(X - b.x) <= b.hx) & (np.abs(Y - b.y) <= b.hy)
        for c in self.cylinders:
            occ |= (X - c.x) ** 2 + (Y - c.y) ** 2 <= c.r**2
        return occ

    def free(self, radius: float) -> np.ndarray:
        """Cells where a disc of ``radius`` (m) centred there touches nothing (bool, rows x cols)."""
        from scipy import ndimage

        k = int(np.ceil(radius / RESOLUTION))
        yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
        disc = (xx**2 + yy**2) * RESOLUTION**2 <= radius**2
        return ~ndimage.binary_dilation(self.occupancy, structure=disc)

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """World (x, y) in metres -> grid (row, column), clipped to the grid."""
        rows, cols = self.shape
        i = int(np.clip((y + self.depth / 2) // RESOLUTION, 0, rows - 1))
        j = int(np.clip((x + self.width / 2) // RESOLUTION, 0, cols - 1))
        return i, j

    def centre(self, i: int, j: int) -> tuple[float, float]:
        """Grid (row, column) -> world (x, y) of the cell's centre."""
        return -self.width / 2 + (j + 0.5) * RESOLUTION, -self.depth / 2 + (i + 0.5) * RESOLUTION


def layout_seeds(layouts: str | int) -> tuple[int, ...]:
    """``train`` / ``test`` -> their seeds; an integer -> that one layout."""
    if isinstance(layouts, int | np.integer) and not isinstance(layouts, bool):
        return (int(layouts),)
    if isinstance(layouts, str) and layouts.lstrip("-").isdigit():
        return (int(layouts),)
    if layouts not in LAYOUT_SETS:
        raise choose("layouts", layouts, list(LAYOUT_SETS), "or one layout's seed, e.g. layouts=7")
    return LAYOUT_SETS[layouts]


def generate(seed: int, width: float = 14.0, depth: float = 8.0, obstacles: int = 10, interior: bool = True) -> Layout:
    """The layout of ``seed`` (deterministic): partitions with doorways or a corridor (``interior``; else
    one empty room), then up to ``obstacles`` boxes and cylinders kept clear of doorways, in seeded
    colours and textures."""
    if not (4.0 <= width <= 40.0 and 4.0 <= depth <= 40.0):
        raise MmdsError(f"arena {width} x {depth} m: each side must be from 4 to 40 m")
    if not 0 <= int(obstacles) <= 24:
        raise MmdsError(f"obstacles={obstacles}: choose 0 to 24")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 7])
    wall_rgb = WALL_COLOURS[rng.integers(len(WALL_COLOURS))]
    hw, hd, t = width / 2, depth / 2, WALL_T / 2
    walls = [Box(0.0, hd - t, hw, t, wall_rgb), Box(0.0, -hd + t, hw, t, wall_rgb),
             Box(hw - t, 0.0, t, hd, wall_rgb), Box(-hw + t, 0.0, t, hd, wall_rgb)]
    doors: list[tuple[float, float]] = []
    kind = "corridor" if rng.random() < 0.3 else "rooms"
    if not interior:
        kind = "room"
    elif kind == "rooms":
        # one or two partition walls across the arena's width, each with a doorway
        n = int(rng.integers(1, 3))
        if n == 1:
            xs = rng.uniform(-hw + 2.5, hw - 2.5, 1)
        else:
            xs = np.array([-hw / 3, hw / 3]) + rng.uniform(-1, 1, 2)
        for x in xs:
            w = rng.uniform(*DOOR)
            yc = rng.uniform(-hd + w / 2 + 0.6, hd - w / 2 - 0.6)
            walls += _wall_with_gap_y(float(x), -hd, hd, yc, w, wall_rgb)
            doors.append((float(x), float(yc)))
        if rng.random() < 0.5:  # a half wall along the width in one room, with a doorway
            y = rng.uniform(-hd / 2, hd / 2)
            x0, x1 = -hw, float(xs[0])
            w = rng.uniform(*DOOR)
            xc = rng.uniform(x0 + w / 2 + 0.6, x1 - w / 2 - 0.6) if x1 - x0 > w + 1.4 else (x0 + x1) / 2
            walls += _wall_with_gap_x(float(y), x0, x1, xc, w, wall_rgb)
            doors.append((float(xc), float(y)))
    elif kind == "corridor":
        # a corridor along the width: two walls, each open at two places
        half = rng.uniform(0.8, 1.1)
        yc = rng.uniform(-hd / 3, hd / 3)
        for y in (yc - half, yc + half):
            gaps = np.sort(rng.uniform(-hw + 1.5, hw - 1.5, 2))
            if gaps[1] - gaps[0] < 3.0:
                gaps = np.array([-hw / 2, hw / 2])
            w = rng.uniform(*DOOR)
            walls += _wall_with_gaps_x(float(y), -hw, hw, [float(g) for g in gaps], w, wall_rgb)
            doors += [(float(g), float(y)) for g in gaps]
    boxes, cyls = _obstacles(rng, width, depth, walls, doors, int(obstacles))
    floor_rgb = FLOOR_COLOURS[rng.integers(len(FLOOR_COLOURS))]
    floor_tex, wall_tex = int(rng.integers(N_FLOOR_TEXTURES)), int(rng.integers(N_WALL_TEXTURES))
    placed = [("box", b) for b in boxes] + [("cyl", c) for c in cyls]
    placed.sort(key=lambda o: o[1].x)  # a fixed order to drop from
    while True:  # one connected free space for the robot: drop obstacles that cut it until it is
        lay = Layout(int(seed), float(width), float(depth), tuple(walls), tuple(o for k, o in placed if k == "box"),
                     tuple(o for k, o in placed if k == "cyl"), floor_rgb, floor_tex, wall_tex, kind, tuple(doors))
        if _connected(lay) or not placed:
            return lay
        placed.pop(int(rng.integers(len(placed))))


def _connected(lay: Layout) -> bool:
    from scipy import ndimage

    return ndimage.label(lay.free(ROBOT_RADIUS + CLEARANCE))[1] == 1


def _wall_with_gap_y(x, y0, y1, yc, w, rgb) -> list[Box]:
    """A wall at ``x`` from ``y0`` to ``y1`` with a doorway of width ``w`` centred at ``yc``."""
    t = WALL_T / 2
    a, b = (y0, yc - w / 2), (yc + w / 2, y1)
    return [Box(x, (lo + hi) / 2, t, (hi - lo) / 2, rgb) for lo, hi in (a, b) if hi - lo > 0.05]


def _wall_with_gap_x(y, x0, x1, xc, w, rgb) -> list[Box]:
    return _wall_with_gaps_x(y, x0, x1, [xc], w, rgb)


def _wall_with_gaps_x(y, x0, x1, centres, w, rgb) -> list[Box]:
    t = WALL_T / 2
    edges = [x0] + [e for c in centres for e in (c - w / 2, c + w / 2)] + [x1]
    return [Box((lo + hi) / 2, y, (hi - lo) / 2, t, rgb) for lo, hi in zip(edges[::2], edges[1::2]) if hi - lo > 0.05]


def _obstacles(rng, width, depth, walls, doors, n) -> tuple[list[Box], list[Cylinder]]:
    """Up to ``n`` obstacles, 0.9 m clear of doorways and 0.3 m of each other."""
    boxes: list[Box] = []
    cyls: list[Cylinder] = []
    placed: list[tuple[float, float, float]] = []  # x, y, bounding radius
    for _ in range(n * 20):
        if len(placed) >= n:
            break
        rgb = tuple(float(v) for v in rng.uniform(0.1, 0.95, 3))
        x, y = rng.uniform(-width / 2 + 0.5, width / 2 - 0.5), rng.uniform(-depth / 2 + 0.5, depth / 2 - 0.5)
        if rng.random() < 0.5:
            hx, hy = rng.uniform(0.15, 0.5, 2)
            r = float(np.hypot(hx, hy))
        else:
            r = hx = hy = rng.uniform(0.15, 0.35)
        if any(np.hypot(x - dx, y - dy) < r + 0.9 for dx, dy in doors):
            continue
        if any(np.hypot(x - px, y - py) < r + pr + 0.3 for px, py, pr in placed):
            continue
        placed.append((x, y, r))
        if hx is hy:
            cyls.append(Cylinder(float(x), float(y), float(r), rgb))
        else:
            boxes.append(Box(float(x), float(y), float(hx), float(hy), rgb))
    return boxes, cyls


def clearance_cost(layout: Layout, margin: float = 0.3, weight: float = 6.0) -> np.ndarray:
    """Per-cell step cost ``1 + weight x (1 - c / margin)`` where the robot's clearance ``c`` (m from its
    edge to the nearest wall or obstacle) is below ``margin``, else 1 (the expert's planning cost)."""
    from scipy import ndimage

    c = ndimage.distance_transform_edt(~layout.occupancy) * RESOLUTION - ROBOT_RADIUS
    return 1.0 + weight * np.clip(1.0 - c / margin, 0.0, 1.0)


class Geodesic:
    """Shortest paths on a layout's free cells (8-connected, diagonal steps sqrt(2) cells), from one
    goal cell to every cell: SciPy's Dijkstra (``scipy.sparse.csgraph``). Distances in metres,
    ``inf`` where the goal cannot be reached. ``cost`` (per cell, >= 1) weights each step by the mean
    cost of its two cells: paths that keep clear of walls (:func:`clearance_cost`); distances are
    then costs, not metres."""

    def __init__(self, free: np.ndarray, goal: tuple[int, int], cost: np.ndarray | None = None):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        rows, cols = free.shape
        idx = np.arange(rows * cols).reshape(rows, cols)

        src, dst, w = [], [], []
        for step in ((0, 1), (1, 0), (1, 1), (1, -1)):
            di, dj = step
            rs = slice(0, rows - di)
            cs = slice(max(0, -dj), cols - max(0, dj))
            rs2, cs2 = slice(di, rows), slice(max(0, -dj) + dj, cols - max(0, dj) + dj)
            ok = free[rs, cs] & free[rs2, cs2]
            if di and dj:  # no corner cutting: both side cells free too
                ok &= free[rs2, cs] & free[rs, cs2]
            src.append(idx[rs, cs][ok])
            dst.append(idx[rs2, cs2][ok])
            step_m = RESOLUTION * (np.sqrt(2.0) if di and dj else 1.0)
            w.append(step_m * (0.5 * (cost[rs, cs][ok] + cost[rs2, cs2][ok]) if cost is not None else 1.0)
                     * np.ones(int(ok.sum())))
        s, d, ww = np.concatenate(src), np.concatenate(dst), np.concatenate(w)
        graph = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([s, d]), np.concatenate([d, s]))),
                           shape=(rows * cols, rows * cols)).tocsr()
        self.shape, self.goal = (rows, cols), goal
        dist, pred = dijkstra(graph, indices=int(idx[goal]), return_predecessors=True)
        self.distance = dist.reshape(rows, cols)
        self._pred = pred

    def path(self, start: tuple[int, int]) -> list[tuple[int, int]]:
        """Cells from ``start`` to the goal along a shortest path ([] when unreachable)."""
        rows, cols = self.shape
        n = start[0] * cols + start[1]
        if not np.isfinite(self.distance[start]):
            return []
        out = [start]
        while self._pred[n] >= 0:
            n = int(self._pred[n])
            out.append((n // cols, n % cols))
        return out
