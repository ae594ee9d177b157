"""The point-goal task (a dm_control ``base.Task``): layouts, start and goal, reward, termination, metrics.

Reward ``reward="got"`` (the default), Depth Matters Eqs. 2-6 (weights are task options; the paper gives
no values for eta_h, eta_a):

    r_t = r_h + r_a + r_g + r_c                                   (Eq. 2)
    r_h = eta_h (||p_{t-1} - q|| - ||p_t - q||)                    (Eq. 3, progress towards the goal q)
    r_a = lambda_a (v_t - eta_a |omega_t|)                         (Eq. 4; lambda_a = 1 is the literal form)
    r_g = +100 if d_t <= xi else 0                                 (Eq. 5, xi = 0.5 m)
    r_c = -100 on a collision, else 0                              (Eq. 6)

``lambda_a`` (``action_weight``) is mmds' addition, default 0.1: Eq. 4 unscaled pays up to +1 per
0.1 s step, +300 over an episode of 300 steps for driving in circles, which would outweigh the +100
goal; docs/nav.md says so. A collision is a step on which the robot newly touches a wall or obstacle
(MuJoCo contacts of the robot's geoms with anything but the floor). ``collision="terminate"``
(GoT-SAC) ends the episode there; ``"count"`` (A2C) lets it go on and counts.

Reward ``reward="a2c"``, A2C §4.1 ("reaching and seeing the target object can win a reward of +10, while
collision will bring -1 ... a dense reward of (d_{t-1} - d_t) is given to it at every time step ... The
living penalty of -0.01"), with terms

    r_d = g_{t-1} - g_t        (progress; g: geodesic distance to the goal, see :meth:`PointGoal.geodesic_distance`)
    r_g = +10 on success, r_c = -1 on a collision, r_l = -0.01 every step

A2C calls d_t "the distance between the robot and target object" without saying which: mmds takes the
geodesic (SPL's shortest path is one), falling back to the Euclidean distance where the robot is off
the grid's free cells. eta_h, eta_a, action_weight, success_reward and collision_penalty apply to
``got`` only.

Metrics (``metrics()``, in every step's ``info``): ``success``, ``collisions``, ``path_length`` (m
driven), ``shortest_path`` (m, the grid geodesic from start to goal on the robot's configuration
space), ``spl`` = success x shortest / max(path, shortest) (Anderson et al. 2018).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from mmds.envs.nav.layout import CLEARANCE, ROBOT_RADIUS, Geodesic, Layout, clearance_cost, generate, layout_seeds
from mmds.envs.nav.model import NavPhysics, apply_layout, load_physics
from mmds.envs.nav.options import NavOptions

EXPERT_MARGIN = 0.35  # m of clearance the expert's plan prefers
#: reward="a2c" (A2C §4.1): +10 reaching the goal, -1 per collision, (d_{t-1} - d_t), -0.01 living penalty
A2C_SUCCESS_REWARD = 10.0
A2C_COLLISION_PENALTY = 1.0
A2C_LIVING_PENALTY = 0.01
GEODESIC_WINDOW = (3, 6)  # cells searched around the robot for free cells to read the geodesic from


@dataclass
class Tally:
    """What the current episode has done so far (a new one at every ``initialize_episode``)."""

    prev_d: float  # m from the robot to the goal after the previous step
    prev_g: float = float("nan")  # m of geodesic to the goal after the previous step (reward="a2c")
    path_length: float = 0.0  # m driven
    collisions: int = 0  # contacts begun
    steps: int = 0  # agent steps
    touching: bool = False  # the robot touches a wall or obstacle now
    collided: bool = False  # this step began a contact
    succeeded: bool = False  # within goal_radius of the goal
    reward: float = 0.0  # this step's r_t (Eq. 2, or A2C's)
    terms: dict[str, float] = field(default_factory=dict)  # this step's r_h, r_a, r_g, r_c (a2c: r_d, r_g, r_c, r_l)
    pose_before: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (x m, y m, yaw rad) before this step


class PointGoal(base.Task):
    """Drive to a goal point on a seeded layout; see the module docstring."""

    def __init__(self, opts: NavOptions, random=None):
        super().__init__(random=random)
        self.opts = opts
        self.seeds = layout_seeds(opts.layouts)
        self._layouts: dict[int, tuple[Layout, np.ndarray]] = {}  # seed -> layout, free cells
        self.layout: Layout | None = None
        self._action_spec: specs.BoundedArray | None = None  # built on first use (asked every step)

    # ---- layouts and episodes -------------------------------------------------------------
    def layout_for(self, seed: int) -> tuple[Layout, np.ndarray]:
        if seed not in self._layouts:
            if len(self._layouts) > 64:
                self._layouts.clear()
            w, d = self.opts.size
            lay = generate(seed, w, d, self.opts.obstacles, self.opts.interior)
            self._layouts[seed] = (lay, lay.free(ROBOT_RADIUS + CLEARANCE))
        return self._layouts[seed]

    def initialize_episode(self, physics: NavPhysics) -> None:
        seed = self.seeds[int(self.random.randint(len(self.seeds)))]
        self.layout, free = self.layout_for(seed)
        apply_layout(physics, self.layout)
        cells = np.argwhere(free)
        start = tuple(cells[self.random.randint(len(cells))])
        reach = Geodesic(free, start).distance
        ok = np.isfinite(reach) & (reach >= self.opts.min_goal_distance)
        if not ok.any():  # a small arena: the farthest reachable cells
            fin = np.isfinite(reach)
            ok = fin & (reach >= 0.8 * reach[fin].max())
        goals = np.argwhere(ok)
        goal = tuple(goals[self.random.randint(len(goals))])
        self.geodesic = Geodesic(free, goal)
        self._expert_geodesic = None  # built on first use (the expert keeps a wider berth)
        self.start_cell, self.goal_cell = start, goal
        self.goal = np.array(self.layout.centre(*goal))
        x, y = self.layout.centre(*start)
        physics.set_robot_pose(x, y, float(self.random.uniform(-np.pi, np.pi)))
        physics.command = np.zeros(2)
        physics.forward()
        self.shortest = float(self.geodesic.distance[start])
        self.tally = Tally(prev_d=self.distance(physics))
        if self.opts.reward == "a2c":
            self.tally.prev_g = self.geodesic_distance(physics)

    # the episode's tally under the names the environment and the metrics read
    @property
    def collided(self) -> bool:
        return self.tally.collided

    @property
    def succeeded(self) -> bool:
        return self.tally.succeeded

    @property
    def terms(self) -> dict[str, float]:
        return self.tally.terms

    def expert_geodesic(self) -> Geodesic:
        """The expert's plan: shortest paths weighted to keep ``EXPERT_MARGIN`` of clearance where the
        layout allows (SPL uses the unweighted :attr:`geodesic`)."""
        if self._expert_geodesic is None:
            free = self.layout_for(self.layout.seed)[1]
            cost = clearance_cost(self.layout, EXPERT_MARGIN)
            self._expert_geodesic = Geodesic(free, self.goal_cell, cost)
        return self._expert_geodesic

    def distance(self, physics: NavPhysics) -> float:
        x, y, _ = physics.robot_pose()
        return float(np.hypot(self.goal[0] - x, self.goal[1] - y))

    def geodesic_distance(self, physics: NavPhysics) -> float:
        """m from the robot to the goal along the grid geodesic: the least ``geodesic[c] + |p - centre(c)|``
        over the free cells ``c`` within 3 cells of the robot (within 6 where none is), so it varies
        continuously with the robot's position; the Euclidean distance where no free cell is that near
        (the robot off the configuration-space grid, e.g. squeezed through a gap under 0.5 m)."""
        x, y, _ = physics.robot_pose()
        lay, dist = self.layout, self.geodesic.distance
        i, j = lay.cell(x, y)
        rows, cols = dist.shape
        for r in GEODESIC_WINDOW:
            i0, i1, j0, j1 = max(0, i - r), min(rows, i + r + 1), max(0, j - r), min(cols, j + r + 1)
            win = dist[i0:i1, j0:j1]
            ok = np.isfinite(win)
            if ok.any():
                ii, jj = np.nonzero(ok)
                cx, cy = lay.centre(ii + i0, jj + j0)
                return float(np.min(win[ok] + np.hypot(cx - x, cy - y)))
        return self.distance(physics)

    def goal_polar(self, physics: NavPhysics) -> np.ndarray:
        """(distance m, bearing rad in [-pi, pi), positive to the left) of the goal in the robot frame."""
        x, y, yaw = physics.robot_pose()
        dx, dy = self.goal[0] - x, self.goal[1] - y
        bearing = (np.arctan2(dy, dx) - yaw + np.pi) % (2 * np.pi) - np.pi
        return np.array([np.hypot(dx, dy), bearing], np.float64)

    # ---- control ----------------------------------------------------------------------------
    def action_spec(self, physics):
        if self._action_spec is None:  # dm_control asks every step: built once (0.08 ms a step)
            o = self.opts
            self._action_spec = specs.BoundedArray((2,), np.float64, [0.0, -o.w_max], [o.v_max, o.w_max],
                                                   name="v,omega")
        return self._action_spec

    def before_step(self, action, physics: NavPhysics) -> None:
        o = self.opts
        a = np.asarray(action, np.float64).reshape(2)
        physics.command = np.array([np.clip(a[0], 0.0, o.v_max), np.clip(a[1], -o.w_max, o.w_max)])
        self.tally.pose_before = physics.robot_pose()

    def after_step(self, physics: NavPhysics) -> None:
        o, t = self.opts, self.tally
        x0, y0, _ = t.pose_before
        x, y, _ = physics.robot_pose()
        t.path_length += float(np.hypot(x - x0, y - y0))
        touching = physics.robot_contacts() > 0
        new_collision = touching and not t.touching
        t.touching = touching
        t.collisions += int(new_collision)
        t.collided = new_collision
        d = self.distance(physics)
        t.succeeded = d <= o.goal_radius
        if o.reward == "a2c":  # A2C §4.1
            g = self.geodesic_distance(physics)
            t.terms = {"r_d": t.prev_g - g, "r_g": A2C_SUCCESS_REWARD if t.succeeded else 0.0,
                       "r_c": -A2C_COLLISION_PENALTY if new_collision else 0.0, "r_l": -A2C_LIVING_PENALTY}
            t.prev_g = g
        else:
            v, w = physics.command
            t.terms = {"r_h": o.eta_h * (t.prev_d - d),  # Eq. 3
                       "r_a": o.action_weight * (v - o.eta_a * abs(w)),  # Eq. 4 (x lambda_a)
                       "r_g": o.success_reward if t.succeeded else 0.0,  # Eq. 5
                       "r_c": -o.collision_penalty if new_collision else 0.0}  # Eq. 6
        t.reward = float(sum(t.terms.values()))  # Eq. 2 (got), A2C's sum (a2c)
        t.prev_d = d
        t.steps += 1

    def get_observation(self, physics: NavPhysics):
        obs = collections.OrderedDict()
        obs["goal"] = self.goal_polar(physics) if self.layout is not None else np.zeros(2)
        obs["velocity"] = np.asarray(physics.command, np.float64).copy()
        return obs

    def get_reward(self, physics) -> float:
        return float(self.tally.reward)

    def get_termination(self, physics):
        if self.succeeded or (self.collided and self.opts.collision == "terminate"):
            return 0.0
        return None

    def metrics(self) -> dict:
        """success (bool), collisions (count), path_length (m), shortest_path (m), spl (0-1), layout (seed)."""
        t = self.tally
        spl = float(t.succeeded) * self.shortest / max(t.path_length, self.shortest, 1e-9)
        return {"success": bool(t.succeeded), "collisions": int(t.collisions),
                "path_length": float(t.path_length), "shortest_path": float(self.shortest), "spl": spl,
                "layout": int(self.layout.seed) if self.layout else -1}


def load(opts: NavOptions, seed: int) -> control.Environment:
    """The dm_control environment of the task (time limit = ``max_steps`` agent steps)."""
    opts.check()
    w, d = opts.size
    physics = load_physics(w, d)
    task = PointGoal(opts, random=np.random.RandomState(seed))
    n_sub = int(round(opts.control_timestep / physics.model.opt.timestep))
    return control.Environment(physics, task, time_limit=(opts.max_steps - 0.5) * opts.control_timestep,
                               n_sub_steps=n_sub)
