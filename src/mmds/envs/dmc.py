"""Multi-modal Gymnasium environment over a task: any dm_control suite task, or another family's.

Observation: a dict keyed like the dataset features (see :mod:`mmds.spec`):

* ``images.<cam>``        (H, W, 3) uint8 RGB after the condition's sensor model
* ``images.<cam>_depth``  (H, W) float32 metric depth (metres along the optical axis)
* ``segmentation.<cam>``  (H, W) int32 geom ids, -1 for background
* ``events.<cam>``        float32 voxel grid (B, H, W) or event frame (2, H, W)
* ``state``               float32 proprioception (names in ``env.spec_streams``)
* the task's own streams  (nav: ``goal``, (2,) float32 distance m, bearing rad)
* ``physics``             float64 full physics state (``physics.get_state()``)

Raw events of the interval since the previous observation are in ``info["events"][cam]``
(structured array x, y, t_ns, p); ``info["t_ns"]`` is the observation's simulation time.

The environment composes three pieces: an :class:`~mmds.envs.task.EnvTask` (the dm_control
environment, default camera, depth range, extra streams, action mapping, metrics), the stream
assembly of :mod:`mmds.envs.streams` and the :class:`~mmds.envs.observer.Observer` (render pass,
sensor models, events, occlusion).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Sequence  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from mmds.envs.cameras import camera_extrinsics  # noqa: E402
from mmds.envs.conditions import Condition, get_condition  # noqa: E402
from mmds.envs.observer import Observer  # noqa: E402
from mmds.envs.renderer import PROFILES, OnePassRenderer, clip_planes  # noqa: E402
from mmds.envs.streams import (  # noqa: E402
    build_streams,
    camera_specs,
    check_event_options,
    event_settings,
    observation_space,
    parse_modalities,
    parse_size,
)
from mmds.envs.substep import step_without_observation  # noqa: E402
from mmds.envs.task import EnvTask, SuiteTask  # noqa: E402
from mmds.errors import MmdsError, choose  # noqa: E402
from mmds.sensors.events import EventConfig  # noqa: E402
from mmds.spec import CameraSpec, StreamSpec  # noqa: E402


class DMCMultiModalEnv(gym.Env):
    """A dm_control task with RGB, depth, segmentation, event and proprioceptive streams.

    ``task`` (an :class:`~mmds.envs.task.EnvTask`) defaults to the dm_control suite task of ``env_id``;
    other families pass their own (:mod:`mmds.envs.nav`).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        env_id: str = "dmc:cartpole-swingup",
        modalities: Sequence[str] = ("rgb", "depth", "state"),
        cameras: Sequence[int | str] | None = None,
        size: int | tuple[int, int] = 84,
        condition: str | Condition = "normal",
        seed: int = 0,
        action_repeat: int | None = None,
        profile: str = "fast",
        events: str | EventConfig | dict | None = "carla-default",
        event_repr: str = "voxel",
        event_bins: int = 5,
        event_subframes: bool = False,
        occlusion: float | None = None,
        task: EnvTask | None = None,
        event_t0: str = "interval",
    ):
        self.env_id = env_id
        self.env_task: EnvTask = task if task is not None else SuiteTask(env_id)
        self.modalities = parse_modalities(modalities)
        if profile not in PROFILES:
            raise choose("visual profile", profile, PROFILES)
        check_event_options(event_repr, event_bins, event_t0)
        self.height, self.width = parse_size(size)
        cond = get_condition(condition, occlusion)
        ev = event_settings(events, event_repr, event_bins, event_subframes, cond, event_t0)
        self.action_repeat = int(action_repeat or self.env_task.default_action_repeat())
        if self.action_repeat < 1:
            raise MmdsError(f"action_repeat must be >= 1, got {action_repeat}")
        self._dmc = self.env_task.load(cond, int(seed))
        model = self._dmc.physics.model
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        cond.lighting.apply_to_model(model)
        cams = cameras if cameras is not None else [self.env_task.default_camera()]
        self.cameras: list[CameraSpec] = camera_specs(model, cams, (self.height, self.width))
        self._observer = Observer(self._dmc.physics, self.modalities, self.cameras, cond, ev, profile,
                                  self.depth_max, seed=int(seed))
        self.spec_streams: list[StreamSpec] = self._build_streams()
        self._observer.streams = self.spec_streams
        self.observation_space = observation_space(self.spec_streams)
        self.action_space = self.env_task.action_space(self._dmc.action_spec())
        self.seed_value = int(seed)
        self._dmc.task._random = np.random.RandomState(int(seed))
        self._ended = False

    def _build_streams(self) -> list[StreamSpec]:
        near, far = clip_planes(self._dmc.physics.model)
        depth = {"kind": "clip_scale", "min": 0.0, "max": self.depth_max, "near": near, "far": far}
        return build_streams(self.cameras, self.modalities, self._observer.events, depth,
                             self._dmc.observation_spec(), self._dmc.physics, self.env_task.extra_streams())

    # ---- what the pieces hold ------------------------------------------------------------
    @property
    def domain(self) -> str:
        """The task's domain (``cartpole``; ``nav``)."""
        return self.env_task.domain

    @property
    def task(self) -> str:
        """The task's name within its domain (``swingup``; ``pointgoal``)."""
        return self.env_task.name

    @property
    def condition(self) -> Condition:
        return self._observer.condition

    @property
    def profile(self) -> str:
        return self._observer.profile

    @property
    def event_config(self) -> EventConfig:
        return self._observer.events.config

    @property
    def event_repr(self) -> str:
        return self._observer.events.repr

    @property
    def event_bins(self) -> int:
        return self._observer.events.bins

    @property
    def event_t0(self) -> str:
        """The voxel grids' time origin: ``interval`` (the frame interval's start) or ``first``."""
        return self._observer.events.t0

    @property
    def event_subframes(self) -> bool:
        return self._observer.events.subframes

    @property
    def camera_ids(self) -> list[int]:
        """MuJoCo ids of the cameras (-1: the free camera)."""
        return [c.id for c in self.cameras]

    @property
    def fps(self) -> float:
        """Observations per second of simulation time (1 / (control timestep x action repeat))."""
        return 1.0 / (self._dmc.control_timestep() * self.action_repeat)

    @property
    def renderer(self) -> OnePassRenderer:
        """The one-pass renderer, created on first use (no OpenGL context before)."""
        return self._observer.renderer

    @property
    def depth_max(self) -> float:
        """Upper end of the depth range worth storing for this task (metres; the task's)."""
        return self.env_task.depth_max(self._dmc.physics)

    @property
    def physics(self):
        """The dm_control ``Physics`` (for ray casts, state access and re-rendering)."""
        return self._dmc.physics

    # ---- set-up -------------------------------------------------------------------------
    def _seed_all(self, seed: int) -> None:
        """Seed the task, every sensor's noise and the occlusion draw from one integer."""
        self.seed_value = seed
        self._dmc.task._random = np.random.RandomState(seed)
        self._observer.seed(seed)

    # ---- geometry -------------------------------------------------------------------------
    def camera_extrinsics(self, camera: str | int) -> np.ndarray:
        """T_world_camera (4x4, optical frame) of a camera at the current state."""
        cam = self._camera(camera)
        return camera_extrinsics(self._dmc.physics, cam.id)

    def _camera(self, camera: str | int) -> CameraSpec:
        for c in self.cameras:
            if camera in (c.name, c.id):
                return c
        raise choose("camera", camera, [c.name for c in self.cameras], "cameras of this environment")

    # ---- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed_all(int(seed))
        ts = self._dmc.reset()
        self._ended = False
        self._observer.reset()
        obs, info = self._observer.observe(ts, self.env_task.extra_observation(ts), first=True)
        info.update(self.env_task.reset_info())
        return obs, info

    def step(self, action):
        if self._ended:
            raise MmdsError("the episode has ended (terminated or truncated): call reset() before stepping again")
        action = self.env_task.command(action).reshape(self._dmc.action_spec().shape)
        reward, ts = 0.0, None
        for i in range(self.action_repeat):  # observations of all but the repeat's last step are never read
            ts = self._dmc.step(action) if i == self.action_repeat - 1 else step_without_observation(self._dmc, action)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
            if self.event_subframes and i < self.action_repeat - 1:
                self._observer.substep()
        obs, info = self._observer.observe(ts, self.env_task.extra_observation(ts))
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        info["discount"] = float(ts.discount)
        terminated, truncated = self.env_task.end_step(terminated, truncated, info)
        self._ended = terminated or truncated
        return obs, reward, terminated, truncated, info

    def render(self):
        """RGB of the first camera (gymnasium's ``rgb_array`` render mode), (H, W, 3) uint8."""
        return self.renderer.render(self.camera_ids[0], depth=False).rgb

    def close(self):
        self._observer.close()
        self._dmc.close()

    # ---- description ---------------------------------------------------------------------
    def describe(self) -> dict:
        """The environment's part of a dataset spec (JSON-serialisable)."""
        spec = self._dmc.action_spec()
        ev = self._observer.events
        d = {
            "env": self.env_id,
            "domain": self.domain,
            "task": self.task,
            "fps": self.fps,
            "action_repeat": self.action_repeat,
            "control_timestep": self._dmc.control_timestep(),
            "size": [self.height, self.width],
            "profile": self.profile,
            "seed": self.seed_value,
            "modalities": list(self.modalities),
            "cameras": [c.to_dict() | {"T_world_camera_at_reset": self._safe_extrinsics(c)} for c in self.cameras],
            "streams": [s.to_dict() for s in self.spec_streams],
            "condition": self.condition.to_dict(),
            "events": {"simulator": ev.config.to_dict(), "representation": ev.repr, "bins": ev.bins,
                       "subframes": ev.subframes} if "events" in self.modalities else None,
            "action": {
                "shape": list(spec.shape),
                "low": np.broadcast_to(spec.minimum, spec.shape).tolist(),
                "high": np.broadcast_to(spec.maximum, spec.shape).tolist(),
            },
        }
        return self.env_task.describe(d)

    def _safe_extrinsics(self, c: CameraSpec):
        return None if c.id == -1 else camera_extrinsics(self._dmc.physics, c.id).tolist()
