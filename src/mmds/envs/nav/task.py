"""The point-goal task (a dm_control ``base.Task``): layouts, start and goal, reward, termination, metrics.

Reward, Depth Matters Eqs. 2-6 (weights are task options; the paper gives no values for eta_h, eta_a):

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

Metrics (``metrics()``, in every step's ``info``): ``success``, ``collisions``, ``path_length`` (m
driven), ``shortest_path`` (m, the grid geodesic from start to goal on the robot's configuration
space), ``spl`` = success x shortest / max(path, shortest) (Anderson et al. 2018).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from mmds.envs.nav.layout import CLEARANCE, ROBOT_RADIUS, Geodesic, Layout, clearance_cost, generate, layout_seeds
from mmds.envs.nav.model import NavPhysics, apply_layout, load_physics
from mmds.errors import MmdsError, choose

ACTIONS = ("continuous", "discrete")
COLLISIONS = ("terminate", "count")
EXPERT_MARGIN = 0.35  # m of clearance the expert's plan prefers
#: discrete mode (A2C / RoboTHOR): forward 0.25 m, turn left 30 deg, turn right 30 deg per step
DISCRETE = ((0.25, 0.0), (0.0, np.deg2rad(30.0)), (0.0, -np.deg2rad(30.0)))


@dataclass(frozen=True)
class NavOptions:
    """Task options (``make_env("nav:pointgoal", layouts="test", collision="count", ...)``)."""

    layouts: str = "train"  # train | test | one layout's seed
    actions: str = "continuous"  # continuous (v, omega) | discrete (forward / left / right)
    collision: str = "terminate"  # terminate | count
    arena: str = "14x8"  # width x depth in metres (Depth Matters Table 2)
    obstacles: int = 10
    interior: bool = True  # partition walls / corridors; False: one empty room (with its obstacles)
    min_goal_distance: float = 6.0  # m, geodesic (Table 2)
    goal_radius: float = 0.5  # xi (m)
    max_steps: int = 300  # agent steps (Table 2)
    v_max: float = 1.0  # m/s (Table 1)
    w_max: float = 2.0  # rad/s
    eta_h: float = 10.0
    eta_a: float = 0.5
    action_weight: float = 0.1  # lambda_a
    success_reward: float = 100.0
    collision_penalty: float = 100.0

    @property
    def size(self) -> tuple[float, float]:
        try:
            w, d = (float(v) for v in str(self.arena).lower().split("x"))
        except ValueError:
            raise MmdsError(f"arena={self.arena!r}: give WIDTHxDEPTH in metres, e.g. 14x8") from None
        return w, d

    @property
    def control_timestep(self) -> float:
        """Seconds per agent step: 0.1 s continuous; a discrete stride takes 0.3 s (0.83 m/s or 100 deg/s,
        inside v_max and w_max)."""
        return 0.1 if self.actions == "continuous" else 0.3

    def check(self) -> NavOptions:
        if self.actions not in ACTIONS:
            raise choose("actions", self.actions, ACTIONS)
        if self.collision not in COLLISIONS:
            raise choose("collision", self.collision, COLLISIONS)
        layout_seeds(self.layouts)
        self.size  # noqa: B018 - parses the arena
        if not 1 <= int(self.max_steps) <= 100_000:
            raise MmdsError(f"max_steps={self.max_steps}: choose 1 to 100000")
        if self.goal_radius <= 0 or self.v_max <= 0 or self.w_max <= 0 or self.min_goal_distance < 0:
            raise MmdsError("goal_radius, v_max and w_max must be > 0 and min_goal_distance >= 0")
        return self


class PointGoal(base.Task):
    """Drive to a goal point on a seeded layout; see the module docstring."""

    def __init__(self, opts: NavOptions, random=None):
        super().__init__(random=random)
        self.opts = opts
        self.seeds = layout_seeds(opts.layouts)
        self._layouts: dict[int, tuple[Layout, np.ndarray]] = {}  # seed -> layout, free cells
        self.layout: Layout | None = None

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
        self.path_length, self.collisions, self.steps = 0.0, 0, 0
        self._touching = False
        self.collided = self.succeeded = False
        self._prev_d = self.distance(physics)
        self._reward = 0.0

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

    def goal_polar(self, physics: NavPhysics) -> np.ndarray:
        """(distance m, bearing rad in [-pi, pi), positive to the left) of the goal in the robot frame."""
        x, y, yaw = physics.robot_pose()
        dx, dy = self.goal[0] - x, self.goal[1] - y
        bearing = (np.arctan2(dy, dx) - yaw + np.pi) % (2 * np.pi) - np.pi
        return np.array([np.hypot(dx, dy), bearing], np.float64)

    # ---- control ----------------------------------------------------------------------------
    def action_spec(self, physics):
        o = self.opts
        return specs.BoundedArray((2,), np.float64, [0.0, -o.w_max], [o.v_max, o.w_max], name="v,omega")

    def before_step(self, action, physics: NavPhysics) -> None:
        o = self.opts
        a = np.asarray(action, np.float64).reshape(2)
        physics.command = np.array([np.clip(a[0], 0.0, o.v_max), np.clip(a[1], -o.w_max, o.w_max)])
        self._pose_before = physics.robot_pose()

    def after_step(self, physics: NavPhysics) -> None:
        o = self.opts
        x0, y0, _ = self._pose_before
        x, y, _ = physics.robot_pose()
        self.path_length += float(np.hypot(x - x0, y - y0))
        touching = physics.robot_contacts() > 0
        new_collision = touching and not self._touching
        self._touching = touching
        self.collisions += int(new_collision)
        self.collided = new_collision
        d = self.distance(physics)
        self.succeeded = d <= o.goal_radius
        v, w = physics.command
        r_h = o.eta_h * (self._prev_d - d)  # Eq. 3
        r_a = o.action_weight * (v - o.eta_a * abs(w))  # Eq. 4 (x lambda_a)
        r_g = o.success_reward if self.succeeded else 0.0  # Eq. 5
        r_c = -o.collision_penalty if new_collision else 0.0  # Eq. 6
        self._reward = r_h + r_a + r_g + r_c  # Eq. 2
        self.terms = {"r_h": r_h, "r_a": r_a, "r_g": r_g, "r_c": r_c}
        self._prev_d = d
        self.steps += 1

    def get_observation(self, physics: NavPhysics):
        obs = collections.OrderedDict()
        obs["goal"] = self.goal_polar(physics) if self.layout is not None else np.zeros(2)
        obs["velocity"] = np.asarray(physics.command, np.float64).copy()
        return obs

    def get_reward(self, physics) -> float:
        return float(self._reward)

    def get_termination(self, physics):
        if self.succeeded or (self.collided and self.opts.collision == "terminate"):
            return 0.0
        return None

    def metrics(self) -> dict:
        spl = float(self.succeeded) * self.shortest / max(self.path_length, self.shortest, 1e-9)
        return {"success": bool(self.succeeded), "collisions": int(self.collisions),
                "path_length": float(self.path_length), "shortest_path": float(self.shortest), "spl": spl,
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
