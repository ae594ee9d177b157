"""The MuJoCo model of ``nav:pointgoal``: one compiled scene whose walls and obstacles are re-placed
per layout (no recompilation, one renderer for every layout), and a differential-drive robot.

The scene holds pools of box and cylinder geoms; :func:`apply_layout` writes a layout's walls and
obstacles into them (position, size, colour, material, bounding sphere and box, and the world body's
collision flags, which MuJoCo's broadphase reads per body) and parks the rest below the floor with
collisions off. MuJoCo's midphase (a per-body BVH baked at compile time) is disabled so that moved
geoms collide exactly.

Robot: a 0.2 m-radius cylinder on planar joints (slide x, slide y, hinge yaw). It is driven
kinematically: before every physics sub-step :class:`NavPhysics` sets the joint velocities from the
commanded (v, omega) in the robot frame, and contacts stop it at walls. Contacts: walls and obstacles
have contype 1 / conaffinity 2, the robot contype 2 / conaffinity 1, the floor neither, so every
contact involving the robot is with something other than the floor. Camera ``head``: forward-looking
pinhole at 0.38 m, 58 deg vertical field of view (an Intel RealSense D435's).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco

from mmds.envs.nav.layout import N_FLOOR_TEXTURES, N_WALL_TEXTURES, ROBOT_RADIUS, WALL_H, Layout
from mmds.envs.nav.options import PHYSICS_TIMESTEP

ROBOT_Z = 0.13  # chassis centre height (m)
POOL = {"wall": 24, "box": 24, "cyl": 24}
PARK_Z = -10.0
CAMERA_FOVY = 58.0


def scene_xml(width: float, depth: float) -> str:
    """MJCF of the scene for an arena of ``width`` x ``depth`` metres."""
    floors = [
        '<texture name="floor0" type="2d" builtin="checker" rgb1="1 1 1" rgb2=".72 .72 .72" width="256" height="256"/>',
        '<texture name="floor1" type="2d" builtin="flat" mark="random" random="0.15" rgb1="1 1 1" markrgb=".6 .6 .6" '
        'width="256" height="256"/>',
        '<texture name="floor2" type="2d" builtin="flat" mark="edge" rgb1="1 1 1" markrgb=".55 .55 .55" width="256" '
        'height="256"/>',
    ]
    walls = ['<texture name="wall1" type="2d" builtin="flat" mark="random" random="0.08" rgb1="1 1 1" '
             'markrgb=".7 .7 .7" width="128" height="128"/>']
    mats = [f'<material name="floor{i}" texture="floor{i}" texrepeat="{width / 2:g} {depth / 2:g}" reflectance="0"/>'
            for i in range(N_FLOOR_TEXTURES)]
    mats += ['<material name="wall0" reflectance="0"/>',
             '<material name="wall1" texture="wall1" texrepeat="4 4" texuniform="true" reflectance="0"/>']
    assert len(mats) == N_FLOOR_TEXTURES + N_WALL_TEXTURES
    pool = []
    for kind, n in POOL.items():
        gtype, size = ("cylinder", "0.2 0.5") if kind == "cyl" else ("box", "0.1 0.1 0.5")
        mat = ' material="wall0"' if kind == "wall" else ""
        pool += [f'<geom name="{kind}{i}" type="{gtype}" size="{size}" pos="0 0 {PARK_Z}" contype="0" '
                 f'conaffinity="0"{mat}/>' for i in range(n)]
    extent = float(np.hypot(width, depth) / 2)
    return f"""
<mujoco model="nav_pointgoal">
  <option timestep="{PHYSICS_TIMESTEP:g}"/>
  <statistic extent="{extent:.3f}" center="0 0 0.5"/>
  <visual>
    <map znear="{0.04 / extent:.5f}" zfar="{40 / extent:.4f}"/>
    <headlight ambient=".35 .35 .35" diffuse=".35 .35 .35" specular="0 0 0"/>
  </visual>
  <asset>
    {"".join(floors + walls + mats)}
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 8" dir="0.3 0.2 -1" directional="true" diffuse=".55 .55 .55" specular=".1 .1 .1"
           castshadow="false"/>
    <light name="fill" pos="0 0 3" dir="-0.3 -0.2 -1" directional="true" diffuse=".2 .2 .2" specular="0 0 0"
           castshadow="false"/>
    <geom name="floor" type="plane" size="{width / 2:g} {depth / 2:g} 0.1" material="floor0" contype="0"
          conaffinity="0"/>
    {"".join(pool)}
    <body name="robot" pos="0 0 {ROBOT_Z}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="chassis" type="cylinder" size="{ROBOT_RADIUS} 0.11" mass="5" rgba=".15 .15 .18 1" solref="0.01 1"
            contype="2" conaffinity="1"/>
      <geom name="mast" type="box" pos="0.12 0 0.17" size="0.03 0.06 0.08" mass="0.2" rgba=".2 .2 .2 1" contype="2"
            conaffinity="1"/>
      <camera name="head" pos="{ROBOT_RADIUS:g} 0 0.25" xyaxes="0 -1 0 0 0 1" fovy="{CAMERA_FOVY:g}"/>
      <site name="lidar" pos="0 0 0.3" group="5" rgba="0 0 0 0"/>
    </body>
  </worldbody>
</mujoco>"""


class NavPhysics(dm_mujoco.Physics):
    """Physics whose ``step`` drives the robot kinematically from ``command`` = (v m/s, omega rad/s)."""

    command = np.zeros(2)

    def robot_pose(self) -> tuple[float, float, float]:
        """(x m, y m, yaw rad) of the robot."""
        q = self.data.qpos
        return float(q[0]), float(q[1]), float(q[2])

    def set_robot_pose(self, x: float, y: float, yaw: float) -> None:
        self.data.qpos[:3] = (x, y, yaw)
        self.data.qvel[:3] = 0.0

    def step(self, nstep: int = 1) -> None:
        v, w = float(self.command[0]), float(self.command[1])
        m, d = self.model.ptr, self.data.ptr
        qpos, qvel = self.data.qpos, self.data.qvel
        for _ in range(int(nstep)):  # math on Python floats: numpy's scalar cos / sin cost more than mj_step here
            yaw = float(qpos[2])
            qvel[0], qvel[1], qvel[2] = v * math.cos(yaw), v * math.sin(yaw), w
            mujoco.mj_step(m, d)

    def robot_contacts(self) -> int:
        """Contacts between the robot and anything but the floor (walls, obstacles)."""
        n = int(self.data.ncon)
        if n == 0:
            return 0
        c = self.data.contact
        g1, g2, dist = c.geom1[:n], c.geom2[:n], c.dist[:n]
        robot = self._robot_mask
        hit = (robot[g1] != robot[g2]) & (g1 != self._floor) & (g2 != self._floor) & (dist < 1e-3)
        return int(hit.sum())

    @property
    def _robot_mask(self) -> np.ndarray:
        if not hasattr(self, "_robot_m"):
            self._robot_m = np.zeros(self.model.ngeom, bool)
            self._robot_m[list(self._robot_geoms)] = True
        return self._robot_m

    @property
    def _robot_geoms(self) -> set[int]:
        if not hasattr(self, "_robot_ids"):
            body = self.model.name2id("robot", "body")
            self._robot_ids = {g for g in range(self.model.ngeom) if int(self.model.geom_bodyid[g]) == body}
        return self._robot_ids

    @property
    def _floor(self) -> int:
        if not hasattr(self, "_floor_id"):
            self._floor_id = int(self.model.name2id("floor", "geom"))
        return self._floor_id


def load_physics(width: float, depth: float) -> NavPhysics:
    physics = NavPhysics.from_xml_string(scene_xml(width, depth))
    physics.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)  # moved geoms collide exactly
    physics.command = np.zeros(2)
    return physics


def apply_layout(physics: NavPhysics, layout: Layout) -> None:
    """Place ``layout``'s walls and obstacles in the geom pools, colour them, and park the rest."""
    model = physics.model
    h = WALL_H / 2
    wall_mat = model.name2id(f"wall{layout.wall_texture}", "material")
    model.geom_matid[model.name2id("floor", "geom")] = model.name2id(f"floor{layout.floor_texture}", "material")
    for i in range(N_FLOOR_TEXTURES):
        model.mat_rgba[model.name2id(f"floor{i}", "material")] = (*layout.floor_rgb, 1.0)
    items = {"wall": [(b.x, b.y, (b.hx, b.hy, h), b.rgb) for b in layout.walls],
             "box": [(b.x, b.y, (b.hx, b.hy, 0.4), b.rgb) for b in layout.boxes],
             "cyl": [(c.x, c.y, (c.r, 0.45, 0.0), c.rgb) for c in layout.cylinders]}
    for kind, n in POOL.items():
        placed = items[kind]
        if len(placed) > n:
            raise ValueError(f"layout {layout.seed}: {len(placed)} {kind}s, the scene has room for {n}")
        for i in range(n):
            g = model.name2id(f"{kind}{i}", "geom")
            if i < len(placed):
                x, y, size, rgb = placed[i]
                half_z = size[1] if kind == "cyl" else size[2]
                model.geom_pos[g] = (x, y, half_z)
                model.geom_size[g] = size
                model.geom_rgba[g] = (*rgb, 1.0)
                model.geom_contype[g], model.geom_conaffinity[g] = 1, 2
                ext = (size[0], size[0], size[1]) if kind == "cyl" else size
                model.geom_aabb[g] = (0.0, 0.0, 0.0, *ext)
                model.geom_rbound[g] = float(np.linalg.norm(ext[1:] if kind == "cyl" else ext))  # cyl: hypot(r, h)
                if kind == "wall":
                    model.geom_matid[g] = wall_mat
            else:
                model.geom_pos[g] = (0.0, 0.0, PARK_Z)
                model.geom_rgba[g] = (0.0, 0.0, 0.0, 0.0)
                model.geom_contype[g] = model.geom_conaffinity[g] = 0
    world = 0  # the broadphase rejects bodies by their compiled OR of geom flags: the pools now collide
    model.body_contype[world], model.body_conaffinity[world] = 1, 2
    physics.forward()
