"""``mmds collect``'s options: :class:`CollectConfig` and the values it may take."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mmds.datasets import lerobot_io
from mmds.datasets.features import RGB_STORAGE
from mmds.errors import MmdsError

FORMATS = ("lerobot", "mcap")
#: LeRobot writers: ``fast`` (:mod:`mmds.datasets.episode_writer`, same files) or lerobot's own
#: ``LeRobotDataset`` add_frame / save_episode (the reference; always used for PNG image storage).
WRITERS = ("fast", "lerobot")
#: --ray-staging: auto (shared where the actor sees DIR), shared, or object-store (files return to the driver)
STAGING = ("auto", "shared", "object-store")
#: Options that must match when resuming (the rest may change: episodes, workers, resume).
RESUME_FIXED = ("env", "env_options", "modalities", "cameras", "size", "max_steps", "policy", "noise", "condition",
                 "seed", "format", "profile", "events", "event_repr", "event_tensor", "codec", "rgb_storage",
                 "action_repeat", "event_subframes", "occlusion")


@dataclass
class CollectConfig:
    """Options of ``mmds collect`` (same names on the command line and in ``--config`` files)."""

    env: str = "dmc:cartpole-swingup"
    modalities: tuple[str, ...] = ("rgb", "depth", "state")
    cameras: tuple[str, ...] | None = None
    size: int = 84
    episodes: int = 10
    max_steps: int = 100
    policy: str = "random"
    noise: float = 0.0
    condition: str = "normal"
    seed: int = 0
    format: tuple[str, ...] = ("lerobot",)
    workers: int = 1
    out: str = "data/cartpole"
    resume: bool = False
    profile: str = "fast"
    events: str = "carla-default"
    event_repr: str = "voxel"
    event_tensor: bool = False
    codec: str = "h264"
    rgb_storage: str = "video"
    writer: str = "fast"
    action_repeat: int | None = None
    event_subframes: bool = False
    occlusion: float | None = None
    env_options: dict = field(default_factory=dict)  # task options (nav: layouts, collision, actions, ...)
    backend: str = "local"  # local (processes on this machine) or ray (mmds.record.ray_actors)
    ray_address: str = ""  # ray: auto, HOST:PORT, or empty for a private local Ray
    ray_num_cpus: float = 1.0  # ray: CPUs per recorder actor
    ray_num_gpus: float = 0.0  # ray: GPUs per recorder actor (EGL rendering on it)
    ray_staging: str = "auto"  # ray: auto | shared (DIR on every node) | object-store
    extra: dict = field(default_factory=dict)

    def validate(self) -> CollectConfig:
        if self.episodes < 1 or self.max_steps < 1:
            raise MmdsError("--episodes and --max-steps must be at least 1")
        if self.workers < 1:
            raise MmdsError(f"--workers must be at least 1, got {self.workers}")
        from mmds.cluster import check_backend

        check_backend(self.backend)
        if self.backend == "ray":
            from mmds.cluster import require_ray

            require_ray()
            if self.ray_staging not in STAGING:
                raise MmdsError(f"unknown --ray-staging {self.ray_staging!r}: choose auto, shared or object-store")
            if self.ray_num_cpus < 0 or self.ray_num_gpus < 0:
                raise MmdsError("--ray-num-cpus and --ray-num-gpus must be at least 0")
            from mmds.cluster import check_address

            check_address(self.ray_address)
        if self.codec not in lerobot_io.CODECS:
            raise MmdsError(f"unknown video codec {self.codec!r}: choose one of {', '.join(lerobot_io.CODECS)}")
        if self.rgb_storage not in RGB_STORAGE:
            raise MmdsError(f"unknown --rgb-storage {self.rgb_storage!r}: choose video or image")
        if self.writer not in WRITERS:
            raise MmdsError(f"unknown --writer {self.writer!r}: choose fast or lerobot")
        bad = [f for f in self.format if f not in FORMATS]
        if bad or not self.format:
            raise MmdsError(f"unknown --format {bad[0] if bad else ''!r}: choose lerobot, mcap or lerobot,mcap")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("extra")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
