"""Multi-modal Gymnasium environment over any dm_control suite task.

Observation: a dict keyed like the dataset features (see :mod:`mmds.spec`):

* ``images.<cam>``        (H, W, 3) uint8 RGB after the condition's sensor model
* ``images.<cam>_depth``  (H, W) float32 metric depth (metres along the optical axis)
* ``segmentation.<cam>``  (H, W) int32 geom ids, -1 for background
* ``events.<cam>``        float32 voxel grid (B, H, W) or event frame (2, H, W)
* ``state``               float32 proprioception (names in ``env.spec_streams``)
* ``physics``             float64 full physics state (``physics.get_state()``)

Raw events of the interval since the previous observation are in ``info["events"][cam]``
(structured array x, y, t_ns, p); ``info["t_ns"]`` is the observation's simulation time.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Sequence  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from mmds.envs.cameras import CameraSpec, camera_extrinsics, camera_fovy, camera_name  # noqa: E402
from mmds.envs.conditions import Condition, get_condition, occlusion_rect  # noqa: E402
from mmds.envs.registry import DEFAULT_CAMERA, default_action_repeat, parse_env_id  # noqa: E402
from mmds.envs.renderer import PROFILES, OnePassRenderer, clip_planes  # noqa: E402
from mmds.errors import MmdsError, choose  # noqa: E402
from mmds.sensors.events import EventConfig, EventSimulator, event_config, luminance  # noqa: E402
from mmds.sensors.representations import REPRESENTATIONS, representation_shape, to_tensor  # noqa: E402
from mmds.spec import MODALITIES, StreamSpec, stream_key  # noqa: E402

MAX_SIZE = 2048


def _parse_size(size) -> tuple[int, int]:
    h, w = (size, size) if isinstance(size, int | np.integer) else tuple(size)
    if not (isinstance(h, int | np.integer) and isinstance(w, int | np.integer)) or h <= 0 or w <= 0:
        raise MmdsError(f"image size must be a positive integer (e.g. 84 or 128), got {size!r}")
    if h > MAX_SIZE or w > MAX_SIZE:
        raise MmdsError(f"image size {size!r} is larger than {MAX_SIZE}: use a smaller --size")
    return int(h), int(w)


def _resolve_cameras(model, cameras: Sequence[int | str]) -> list[int]:
    names = [camera_name(model, i) for i in range(model.ncam)]
    ids = []
    for cam in cameras:
        if isinstance(cam, str) and cam.lstrip("-").isdigit():
            cam = int(cam)
        if isinstance(cam, int | np.integer):
            if not -1 <= cam < model.ncam:
                raise choose("camera", cam, names + list(map(str, range(model.ncam))), "names or ids")
            cid = int(cam)
        elif cam == "free":
            cid = -1
        elif cam in names:
            cid = names.index(cam)
        else:
            raise choose("camera", cam, names + list(map(str, range(model.ncam))), "names or ids")
        if cid in ids:
            raise MmdsError(f"camera {cam!r} is listed twice: name each camera once")
        ids.append(cid)
    if not ids:
        raise MmdsError("no camera given: name at least one camera (e.g. --cameras 0)")
    return ids


class DMCMultiModalEnv(gym.Env):
    """A dm_control task with RGB, depth, segmentation, event and proprioceptive streams."""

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
    ):
        self.env_id = env_id
        self.domain, self.task = self._parse_id(env_id)
        if isinstance(modalities, str):
            modalities = [m for m in modalities.split(",") if m]
        for m in modalities:
            if m not in MODALITIES:
                raise choose("modality", m, MODALITIES)
        self.modalities = tuple(dict.fromkeys(modalities))
        if profile not in PROFILES:
            raise choose("visual profile", profile, PROFILES)
        if event_repr not in REPRESENTATIONS:
            raise choose("event representation", event_repr, REPRESENTATIONS)
        if int(event_bins) < 1:
            raise MmdsError(f"event_bins must be >= 1 (DMR uses 5), got {event_bins}")
        self.height, self.width = _parse_size(size)
        self.condition = get_condition(condition, occlusion)
        base_events = event_config(events)
        self.event_config = event_config(
            base_events, shot_noise_hz=base_events.shot_noise_hz + self.condition.event_noise_hz
        )
        self.event_repr, self.event_bins, self.event_subframes = event_repr, int(event_bins), bool(event_subframes)
        self.profile = profile
        self.action_repeat = int(action_repeat or default_action_repeat(self.domain))
        if self.action_repeat < 1:
            raise MmdsError(f"action_repeat must be >= 1, got {action_repeat}")

        self._dmc = self._load(int(seed))
        physics = self._dmc.physics
        model = physics.model
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        self.condition.lighting.apply_to_model(model)
        cams = cameras if cameras is not None else [self._default_camera()]
        if isinstance(cams, str | int):
            cams = [c for c in str(cams).split(",") if c]
        self.camera_ids = _resolve_cameras(model, cams)
        self.cameras = [
            CameraSpec(camera_name(model, c), c, self.height, self.width, camera_fovy(model, c))
            for c in self.camera_ids
        ]
        self._needs_image = any(m in self.modalities for m in ("rgb", "depth", "segmentation", "events"))
        self._renderer: OnePassRenderer | None = None  # created on first render (no GL context before)
        self._state_spec = self._dmc.observation_spec()
        self.fps = 1.0 / (self._dmc.control_timestep() * self.action_repeat)
        self.spec_streams = self._build_streams()
        self.observation_space = gym.spaces.Dict({s.key: self._space(s) for s in self.spec_streams})
        aspec = self._dmc.action_spec()
        self.action_space = gym.spaces.Box(
            aspec.minimum.astype(np.float32), aspec.maximum.astype(np.float32), dtype=np.float32
        )
        self._seed_all(int(seed))

    # ---- hooks for other task families (mmds.envs.nav) ------------------------------------
    @staticmethod
    def _parse_id(env_id: str) -> tuple[str, str]:
        return parse_env_id(env_id)

    def _load(self, seed: int):
        """The dm_control ``control.Environment`` of the task."""
        from dm_control import suite

        if self.condition.layouts:
            raise MmdsError(f"condition {self.condition.name!r}: layouts= applies to nav: tasks only")
        return suite.load(self.domain, self.task, task_kwargs={"random": seed})

    def _default_camera(self):
        return DEFAULT_CAMERA.get(self.domain, 0)

    def _extra_observation(self, ts) -> dict[str, np.ndarray]:
        """Streams beyond images, state and physics (none for dm_control suite tasks)."""
        return {}

    def _extra_streams(self) -> list[StreamSpec]:
        return []

    @property
    def renderer(self) -> OnePassRenderer:
        """The one-pass renderer, created on first use so that an environment that never renders
        (an option check, a parent process about to fork workers) opens no OpenGL context."""
        if self._renderer is None:
            if not self._needs_image:
                raise MmdsError("this environment has no image modality to render: add rgb, depth, ...")
            self._renderer = OnePassRenderer(self._dmc.physics, self.camera_ids, self.height, self.width, self.profile)
        return self._renderer

    # ---- set-up -------------------------------------------------------------------------
    def _seed_all(self, seed: int) -> None:
        """Seed the task, every sensor's noise and the occlusion draw from one integer."""
        self.seed_value = seed
        self._dmc.task._random = np.random.RandomState(seed)
        self._sensor_rng = np.random.default_rng([seed, 1])
        self._occlusion_rng = np.random.default_rng([seed, 2])
        self._event_sims = (
            {
                c.name: EventSimulator(self.height, self.width, self.event_config, seed=int(seed) * 1000 + i)
                for i, c in enumerate(self.cameras)
            }
            if "events" in self.modalities
            else {}
        )

    def _build_streams(self) -> list[StreamSpec]:
        H, W = self.height, self.width
        near, far = clip_planes(self._dmc.physics.model)
        streams = []
        for cam in self.cameras:
            if "rgb" in self.modalities:
                streams.append(
                    StreamSpec(
                        stream_key("rgb", cam.name),
                        "rgb",
                        (H, W, 3),
                        "uint8",
                        "intensity (0-255)",
                        {"kind": "scale", "scale": 1 / 255},
                        cam.name,
                    )
                )
            if "depth" in self.modalities:
                streams.append(
                    StreamSpec(
                        stream_key("depth", cam.name),
                        "depth",
                        (H, W),
                        "float32",
                        "m",
                        {"kind": "clip_scale", "min": 0.0, "max": self.depth_max, "near": near, "far": far},
                        cam.name,
                    )
                )
            if "segmentation" in self.modalities:
                streams.append(
                    StreamSpec(
                        stream_key("segmentation", cam.name),
                        "segmentation",
                        (H, W),
                        "int32",
                        "geom id (-1 background)",
                        {"kind": "none"},
                        cam.name,
                    )
                )
            shape = representation_shape(self.event_repr, self.event_bins, H, W)
            if "events" in self.modalities and shape is not None:
                streams.append(
                    StreamSpec(
                        stream_key("events", cam.name),
                        "events",
                        shape,
                        "float32",
                        f"events ({self.event_repr})",
                        {"kind": "event_" + self.event_repr, "bins": self.event_bins},
                        cam.name,
                    )
                )
        if "state" in self.modalities:
            names = []
            for key, arr in self._state_spec.items():
                n = int(np.prod(arr.shape))
                names += [key] if n == 1 and arr.shape in ((), (1,)) else [f"{key}[{i}]" for i in range(n)]
            streams.append(
                StreamSpec("state", "state", (len(names),), "float32", "task units", {"kind": "none"}, None, names)
            )
        streams += self._extra_streams()
        physics = self._dmc.physics
        streams.append(
            StreamSpec(
                "physics",
                "physics",
                physics.get_state().shape,
                "float64",
                "qpos, qvel, act",
                {"kind": "none"},
                None,
                [f"qpos[{i}]" for i in range(physics.model.nq)]
                + [f"qvel[{i}]" for i in range(physics.model.nv)]
                + [f"act[{i}]" for i in range(physics.model.na)],
            )
        )
        return streams

    @staticmethod
    def _space(s: StreamSpec) -> gym.spaces.Box:
        if s.modality == "rgb":
            return gym.spaces.Box(0, 255, s.shape, np.uint8)
        if s.modality == "depth":
            return gym.spaces.Box(0.0, np.inf, s.shape, np.float32)
        if s.modality == "segmentation":
            return gym.spaces.Box(-1, np.iinfo(np.int32).max, s.shape, np.int32)
        return gym.spaces.Box(-np.inf, np.inf, s.shape, np.dtype(s.dtype))

    @property
    def depth_max(self) -> float:
        """Upper end of the depth range worth storing for this task (metres).

        Twice the model's spatial extent, rounded up to 0.5 m: it covers the bodies and the
        floor near them; farther surfaces (sky, horizon) are clipped by encoders and writers.
        """
        return float(np.ceil(2.0 * self._dmc.physics.model.stat.extent * 2.0) / 2.0)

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

    @property
    def physics(self):
        """The dm_control ``Physics`` (for ray casts, state access and re-rendering)."""
        return self._dmc.physics

    # ---- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed_all(int(seed))
        ts = self._dmc.reset()
        self._ended = False
        self._pending_events = {c.name: [] for c in self.cameras}
        return self._observe(ts, first=True)

    def step(self, action):
        if getattr(self, "_ended", False):
            raise MmdsError("the episode has ended (terminated or truncated): call reset() before stepping again")
        action = np.asarray(action, dtype=np.float64).reshape(self._dmc.action_spec().shape)
        reward, ts = 0.0, None
        for i in range(self.action_repeat):
            ts = self._dmc.step(action)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
            if self.event_subframes and self._event_sims and i < self.action_repeat - 1:
                self._event_substep()
        obs, info = self._observe(ts)
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        self._ended = terminated or truncated
        info["discount"] = float(ts.discount)
        return obs, reward, terminated, truncated, info

    def render(self):
        """RGB of the first camera (gymnasium's ``rgb_array`` render mode)."""
        return self.renderer.render(self.camera_ids[0], depth=False).rgb

    def close(self):
        self._renderer = None
        self._dmc.close()

    # ---- observation ------------------------------------------------------------------
    def _now_ns(self) -> int:
        return int(round(self._dmc.physics.data.time * 1e9))

    def _radiance(self, rgb8: np.ndarray) -> np.ndarray:
        """8-bit render -> linear radiance at the condition's light level (float32, unclipped)."""
        return rgb8.astype(np.float32) * np.float32(self.condition.lighting.illuminance / 255.0)

    def _event_substep(self) -> None:
        """Render intensity between observations so events see sub-frame motion."""
        t = self._now_ns()
        for cam in self.cameras:
            frame = self.renderer.render(cam.id, rgb=True, depth=False)
            sim = self._event_sims[cam.name]
            self._pending_events[cam.name].append(sim.step(luminance(self._radiance(frame.rgb)), t))

    def _observe(self, ts, first: bool = False):
        mods = self.modalities
        t_now = self._now_ns()
        obs: dict[str, np.ndarray] = {}
        raw: dict[str, np.ndarray] = {}
        cond = self.condition
        for cam in self.cameras if self._needs_image else ():
            want_rgb = "rgb" in mods or "events" in mods
            frame = self.renderer.render(
                cam.id, rgb=want_rgb, depth="depth" in mods, segmentation="segmentation" in mods
            )
            plain = cond.rgb.is_identity and cond.lighting.illuminance == 1.0  # RGB is the render itself
            radiance = self._radiance(frame.rgb) if want_rgb and ("events" in mods or not plain) else None
            if "rgb" in mods:
                obs[stream_key("rgb", cam.name)] = frame.rgb if plain else cond.rgb.apply(radiance, self._sensor_rng)
            if "depth" in mods:
                obs[stream_key("depth", cam.name)] = cond.depth.apply(
                    frame.depth, self._sensor_rng, max_range=self.depth_max
                )
            if "segmentation" in mods:
                obs[stream_key("segmentation", cam.name)] = frame.segmentation
            if "events" in mods:
                sim = self._event_sims[cam.name]
                intensity = luminance(radiance)
                if first:
                    ev = sim.reset(intensity, t_now)
                    t0 = t_now
                else:
                    parts = self._pending_events[cam.name] + [sim.step(intensity, t_now)]
                    self._pending_events[cam.name] = []
                    ev = np.concatenate(parts)
                    t0 = self._t_prev_obs
                raw[cam.name] = ev
                tensor = to_tensor(self.event_repr, ev, self.event_bins, self.height, self.width, t0, t_now)
                if tensor is not None:
                    obs[stream_key("events", cam.name)] = tensor
        if "state" in mods:
            obs["state"] = np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in ts.observation.values()])
        obs.update(self._extra_observation(ts))
        obs["physics"] = self._dmc.physics.get_state().copy()
        info = {"t_ns": t_now, "events": raw}
        if cond.occlusion > 0:
            info["occlusion"] = self._occlude(obs, raw)
        self._t_prev_obs = t_now
        return obs, info

    def _occlude(self, obs: dict, raw: dict) -> dict:
        """DDM occlusion: mask a random rectangle in one randomly chosen image stream."""
        candidates = [s for s in self.spec_streams if s.modality in ("rgb", "depth", "events")]
        if "events" in self.modalities and self.event_repr == "raw":
            candidates += [
                StreamSpec(stream_key("events", c.name), "events", (), "", "", camera=c.name) for c in self.cameras
            ]
        if not candidates:
            return {}
        s = candidates[int(self._occlusion_rng.integers(len(candidates)))]
        y0, x0, h, w = occlusion_rect(self._occlusion_rng, self.height, self.width, self.condition.occlusion)
        if s.key in obs:
            arr = obs[s.key]
            if s.modality == "events":
                arr[:, y0 : y0 + h, x0 : x0 + w] = 0.0
            else:
                arr = obs[s.key] = arr.copy()  # never write into a buffer someone else holds
                arr[y0 : y0 + h, x0 : x0 + w] = 0
        if s.modality == "events":
            ev = raw[s.camera]
            inside = (ev["y"] >= y0) & (ev["y"] < y0 + h) & (ev["x"] >= x0) & (ev["x"] < x0 + w)
            raw[s.camera] = ev[~inside]
        return {"stream": s.key, "rect": [y0, x0, h, w]}

    # ---- description ---------------------------------------------------------------------
    def describe(self) -> dict:
        """The environment's part of a dataset spec (JSON-serialisable)."""
        return {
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
            "events": {
                "simulator": self.event_config.to_dict(),
                "representation": self.event_repr,
                "bins": self.event_bins,
                "subframes": self.event_subframes,
            }
            if "events" in self.modalities
            else None,
            "action": {
                "shape": list(self._dmc.action_spec().shape),
                "low": np.broadcast_to(self._dmc.action_spec().minimum, self._dmc.action_spec().shape).tolist(),
                "high": np.broadcast_to(self._dmc.action_spec().maximum, self._dmc.action_spec().shape).tolist(),
            },
        }

    def _safe_extrinsics(self, c: CameraSpec):
        return None if c.id == -1 else camera_extrinsics(self._dmc.physics, c.id).tolist()
