"""``mmds collect``'s options: :class:`CollectConfig` and the values it may take."""

from __future__ import annotations

from dataclasses import dataclass, replace

from mmds.cluster import check_address, check_backend, require_ray
from mmds.config import check_fields, opt, to_dict
from mmds.errors import MmdsError
from mmds.kinds import CSV, KV, SIZE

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
    """Options of ``mmds collect``: the command line, ``--config`` files, sweep files and
    ``--resume`` all build it with :func:`mmds.config.from_dict`."""

    LABEL = "`mmds collect`"

    env: str = opt("dmc:cartpole-swingup", "Task id, dmc:<domain>-<task> or nav:pointgoal (see `mmds envs`).")
    modalities: tuple[str, ...] = opt(("rgb", "depth", "state"), "Comma-separated: rgb,depth,segmentation,events,"
                                      "state.")
    cameras: tuple[str, ...] | None = opt(None, "Comma-separated camera names or ids (default: the task's usual "
                                          "one).")
    size: int | tuple[int, int] | None = opt(None, "Image size: N or WxH pixels (default: the task family's, 84; "
                                             "nav 160x128).", kind=SIZE)
    episodes: int = opt(10, "Episodes to record (the total, when resuming).", bounds=(1, 10_000_000))
    max_steps: int = opt(100, "Recorded frames per episode.", bounds=(1, 1_000_000))
    policy: str = opt("random", "random, ou (Ornstein-Uhlenbeck), expert (nav: shortest-path follower) or a "
                      "policy checkpoint folder.")
    noise: float = opt(0.0, "Gaussian action noise, std as a fraction of the action half-range.", bounds=(0, None))
    condition: str = opt("normal", "normal, midnight, dazzling, noisy, occlusion (or a+b).")
    seed: int = opt(0, "Base seed: episode i uses seed + i.")
    format: tuple[str, ...] = opt(("lerobot",), "lerobot, mcap or lerobot,mcap.", kind=CSV)
    workers: int = opt(1, "Worker processes (one renderer each); Ray actors with --backend ray.", bounds=(1, 4096))
    out: str = opt("data/cartpole", "Output dataset folder (new, or with --resume).")
    resume: bool = opt(False, "Continue an interrupted collection in --out.")
    profile: str = opt("fast", "Visual profile: fast or standard.")
    events: str = opt("carla-default", "Event-simulator preset (see `mmds envs`).")
    event_repr: str = opt("voxel", "Event tensor: voxel (B x H x W grid) or frame (2 x H x W).")
    event_tensor: bool = opt(False, "Also store the event tensors (raw events always go to the sidecar).")
    codec: str = opt("h264", "RGB video codec: h264 (fast on CPU), libsvtav1 or hevc.")
    rgb_storage: str = opt("video", "video, or image (lossless PNG).")
    writer: str = opt("fast", "LeRobot writer: fast (same files, ~2x less CPU) or lerobot "
                      "(LeRobotDataset.add_frame/save_episode).")
    action_repeat: int | None = opt(None, "Physics steps per action (default: the task's usual, cartpole 8).",
                                    bounds=(1, 1000))
    event_subframes: bool = opt(False, "Also render inside the action repeat, for finer event timing.")
    occlusion: float | None = opt(None, "Masked area ratio of the occlusion condition (default 0.2).",
                                  bounds=(0, 1))
    env_options: dict = opt({}, "Task option key=value (repeatable; nav: layouts=train|test, "
                            "collision=terminate|count, actions=continuous|discrete, arena=14x8, ...).", kind=KV,
                            flag="--env-option")
    backend: str = opt("local", "local (this machine's processes) or ray (a Ray cluster; the ray extra).")
    ray_address: str = opt("", "ray: auto (the cluster `ray start` left here, or RAY_ADDRESS), HOST:PORT, or "
                           "empty for a private local Ray.")
    ray_num_cpus: float = opt(1.0, "ray: CPUs per worker.", bounds=(0, 1024))
    ray_num_gpus: float = opt(0.0, "ray: GPUs per worker (EGL rendering on it).", bounds=(0, 1024))
    ray_staging: str = opt("auto", "ray: auto, shared (--out on every node) or object-store (episodes return to "
                           "the driver).")

    def check(self) -> CollectConfig:
        """Every mistake visible without building the environment, as one-line errors."""
        from mmds.datasets import lerobot_io  # here, not at the top: the CLI builds its options from this
        from mmds.datasets.features import RGB_STORAGE  # module, and `mmds --help` should not load NumPy

        check_fields(self)
        check_backend(self.backend)
        if self.backend == "ray":
            require_ray()
            if self.ray_staging not in STAGING:
                raise MmdsError(f"unknown --ray-staging {self.ray_staging!r}: choose auto, shared or object-store")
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

    def resolved(self) -> CollectConfig:
        """This config with the task family's image size in place of None (what datasets record)."""
        if self.size is not None:
            return self
        return replace(self, size=default_size(self.env))

    def to_dict(self) -> dict:
        return to_dict(self)


def default_size(env: str) -> int | tuple[int, int]:
    """The image size of ``env``'s task family (dm_control 84, DrQ; nav 128 x 160, Depth Matters)."""
    from mmds.envs.families import family_of  # the envs package loads SciPy (~1.4 s): not for `mmds --help`

    return family_of(env).defaults.size
