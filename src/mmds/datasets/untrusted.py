"""Bounds on what a dataset folder declares about itself, checked before anything reads through it.

A dataset can come from anyone (a tarball, a shared disk, a store), so ``meta/info.json``,
``meta/mmds.json`` and the sidecars are data, never instructions: every path they name resolves
inside the dataset, every shape an allocation is sized from is bounded, every number is finite.
A failed check is one :class:`~mmds.errors.MmdsRuntimeError` line naming the file and the field.
Used by ``info``, ``validate``, ``view``, ``cache`` and the training loader.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import re
import stat
import string
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mmds.errors import MmdsError, MmdsRuntimeError

MAX_SIDE = 8192  # px a side of an image or event sensor: the import's sensor cap (rosimport.events.MAX_SENSOR_SIDE)
MAX_CHANNELS = 4  # of one image (RGB(A), grey, depth)
MAX_ELEMENTS = 1 << 28  # values in one frame of one feature (a flattened 8192 x 8192 x 4 array)
MAX_FEATURES = 10_000  # features of one dataset
MAX_EVENTS = 1 << 32  # raw events of one camera in one episode (the sidecar's declared count)
MAX_FPS = 100_000  # Hz
MAX_COUNT = 1 << 40  # info.json's totals (episodes, frames, tasks, chunk size)
FEATURE_KEY = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,199}")  # observation.images.fixed, next.reward, ...
MAX_INFO_JSON = 16 << 20  # bytes of meta/info.json (a 10,000-feature dataset's is ~3 MB)
MAX_MMDS_JSON = 256 << 20  # bytes of meta/mmds.json: ~320 bytes an episode record, so ~800,000 episodes
MAX_CACHE_JSON = 64 << 20  # bytes of a cache's cache.json (its episode bounds: ~20 bytes an episode)
MAX_SMALL_JSON = 1 << 20  # bytes of a staged episode.json, a journal, a lock file
_TEMPLATE_FIELDS = {"video_path": {"video_key", "chunk_index", "file_index"},
                    "data_path": {"chunk_index", "file_index"}}


def damaged(where: object, what: str) -> MmdsError:
    """The one-line error for a dataset file that fails a check (``where`` None: ``what`` alone, for a
    model's ``check()`` that its reader prefixes with the file)."""
    if where is None:
        return MmdsError(what)
    return MmdsRuntimeError(f"{where}: {what}: the dataset is damaged or hostile (restore or re-download it; "
                            "`mmds validate` lists its problems)")


# ---- JSON ---------------------------------------------------------------------------------------
def _no_constant(name: str):
    """``NaN`` is refused; ``Infinity`` / ``-Infinity`` are read as infinities: mmds wrote them for a
    noise-free sensor's ``full_well`` before 2026-12-18, and those datasets stay readable (every field
    that sizes or scales something is checked finite where it is read)."""
    if name in ("Infinity", "-Infinity"):
        return float(name.replace("Infinity", "inf"))
    raise ValueError(f"{name} is not JSON")


def read_capped(path: Path, cap: int, root: Path | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``cap`` bytes (``root``: it must also resolve inside
    ``root``, links followed). A link to ``/dev/zero``, a FIFO, a folder, or a file over the cap is refused
    after reading at most ``cap + 1`` bytes: one :class:`MmdsRuntimeError` line naming the file."""
    path = Path(path)
    if root is not None:
        inside(root, str(path.relative_to(root)), path, "the file")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise damaged(path, f"not readable ({type(exc).__name__})") from None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise damaged(path, "not a regular file")
        parts, got = [], 0  # in pieces: read(cap + 1) would allocate the cap up front
        while got <= cap and (piece := fh.read(min(max(st.st_size, 1 << 16), cap + 1 - got))):
            parts.append(piece)
            got += len(piece)
        data = b"".join(parts)
    if len(data) > cap:
        raise damaged(path, f"is larger than {cap >> 20} MiB, the most mmds reads of it")
    return data


def strict_json(path: Path, cap: int = MAX_INFO_JSON, root: Path | None = None) -> object:
    """The JSON value in ``path`` (read by :func:`read_capped`: a regular file of at most ``cap`` bytes);
    ``NaN`` (not JSON), bad bytes, deep nesting refused (``Infinity``: see :func:`_no_constant`)."""
    data = read_capped(path, cap, root)
    try:
        return json.loads(data, parse_constant=_no_constant)
    except (ValueError, RecursionError, MemoryError) as exc:
        why = str(exc) if "is not JSON" in str(exc) else type(exc).__name__
        raise MmdsRuntimeError(f"{path}: not readable JSON ({why[:80]}): the dataset's metadata is damaged "
                               "(restore it, or pull the dataset again)") from None


def finite(value: object, depth: int = 0) -> object:
    """``value`` with every non-finite float (NaN, inf: not JSON) replaced by None, so the file stays JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if depth > 64:
        return value
    if isinstance(value, dict):
        return {k: finite(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v, depth + 1) for v in value]
    return value


def json_bytes(data: dict) -> bytes:
    """``data`` as indented, strictly valid JSON (non-finite floats written as null)."""
    return json.dumps(finite(data), indent=2, default=str, allow_nan=False).encode()


# ---- numbers and shapes -------------------------------------------------------------------------
def is_int(v: object) -> bool:
    """A whole number (Python's or numpy's), not a bool."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool | np.bool_)


def is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def shape(value: object, where: object, name: str, image: bool = False) -> tuple[int, ...]:
    """``value`` as a bounded shape: 1 to 4 positive whole numbers, at most :data:`MAX_ELEMENTS` values;
    ``image``: (height, width, channels) within :data:`MAX_SIDE` px and :data:`MAX_CHANNELS`."""
    if not isinstance(value, list | tuple) or not 1 <= len(value) <= 4 or not all(is_int(d) and d > 0 for d in value):
        raise damaged(where, f"{name} {str(value)[:60]} is not a shape (1 to 4 positive whole numbers)")
    if math.prod(value) > MAX_ELEMENTS:
        raise damaged(where, f"{name} {list(value)} declares {math.prod(value)} values a frame, more than "
                             f"{MAX_ELEMENTS}")
    if image and (len(value) != 3 or max(value[:2]) > MAX_SIDE or value[2] > MAX_CHANNELS):
        raise damaged(where, f"{name} {list(value)} is not an image of at most {MAX_SIDE} x {MAX_SIDE} px and "
                             f"{MAX_CHANNELS} channels")
    return tuple(value)


def depth_max(value: object, where: object, name: str) -> None:
    """A depth normaliser's or encoding's maximum: a finite number of metres above 0."""
    if not is_number(value) or value <= 0:
        raise damaged(where, f"{name} {str(value)[:40]} is not a depth above 0 m")


# ---- paths --------------------------------------------------------------------------------------
def inside(root: Path, rel: object, where: object, name: str) -> Path:
    """``root / rel``, a file the dataset's own metadata names: a relative name with no ``..`` that
    resolves (links followed) inside ``root``, else refused."""
    root = Path(root)
    if not isinstance(rel, str) or not rel or "\0" in rel or "\\" in rel or os.path.isabs(rel) \
            or ".." in Path(rel).parts:
        raise damaged(where, f"{name} {str(rel)[:80]!r} is not a relative name inside the dataset")
    p = root / rel
    real, top = os.path.realpath(p), os.path.realpath(root)
    if os.path.commonpath([real, top]) != top:
        raise damaged(where, f"{name} {rel!r} resolves outside the dataset (to {real[:80]})")
    return p


def template(value: object, where: object, name: str) -> str:
    """A LeRobot path template (``video_path`` / ``data_path``): a relative name inside the dataset with
    only its own plain fields (``{video_key}``, ``{chunk_index:03d}``, ...)."""
    if not isinstance(value, str) or len(value) > 500:
        raise damaged(where, f"{name} {str(value)[:80]!r} is not a path template")
    try:
        fields = [(f, spec, conv) for _, f, spec, conv in string.Formatter().parse(value) if f is not None]
    except ValueError:
        raise damaged(where, f"{name} {value[:80]!r} is not a path template") from None
    for f, spec, conv in fields:
        plain = spec == "" if f == "video_key" else re.fullmatch(r"0?\d{0,2}d?", spec or "")
        if f not in _TEMPLATE_FIELDS[name] or conv is not None or not plain:
            shown = f"{f}{'!' + conv if conv else ''}{':' + spec if spec else ''}"
            raise damaged(where, f"{name} {value[:80]!r} has the field {{{shown}}}: only "
                                 f"{', '.join(sorted(_TEMPLATE_FIELDS[name]))}, plain or as {{chunk_index:03d}}")
    try:
        sample = value.format(video_key="k", chunk_index=0, file_index=0)
    except (ValueError, KeyError, IndexError, AttributeError, TypeError):
        raise damaged(where, f"{name} {value[:80]!r} is not a path template") from None
    inside(Path("/"), sample, where, name)  # relative, no ".."
    return value


# ---- meta/info.json -----------------------------------------------------------------------------
def check_info(info: object, where: object) -> dict:
    """``meta/info.json`` checked for what mmds reads from it: fps, path templates, features (names,
    dtypes, bounded shapes; depth videos' ``video.depth_max``)."""
    if not isinstance(info, dict):
        raise damaged(where, "not a mapping")
    fps = info.get("fps")
    if not is_number(fps) or not 0 < fps <= MAX_FPS:
        raise damaged(where, f"fps {str(fps)[:40]} is not a frame rate in Hz")
    for k in ("total_episodes", "total_frames", "total_tasks", "chunks_size"):  # lerobot sizes and indexes by them
        if k in info and not (is_int(info[k]) and 0 <= info[k] <= MAX_COUNT):
            raise damaged(where, f"{k} {str(info[k])[:40]} is not a count")
    feats = info.get("features")
    if not isinstance(feats, dict) or not 0 < len(feats) <= MAX_FEATURES:
        raise damaged(where, "features is not a mapping of feature name to description")
    for key, ft in feats.items():
        if not FEATURE_KEY.fullmatch(key) or not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
            raise damaged(where, f"features.{key[:80]} is not a feature (a plain name with a dtype)")
        shape(ft.get("shape"), where, f"features.{key}.shape", image=ft["dtype"] in ("video", "image"))
        extra = ft.get("info")
        if extra is not None and not isinstance(extra, dict):
            raise damaged(where, f"features.{key}.info is not a mapping")
        extra = extra or {}
        if "mmds_shape" in extra and math.prod(shape(extra["mmds_shape"], where, f"features.{key}.info.mmds_shape")) \
                != math.prod(ft["shape"]):
            raise damaged(where, f"features.{key}.info.mmds_shape does not hold its {ft['shape']} values")
        if ft["dtype"] == "video" and extra.get("is_depth_map"):
            for k in ("video.depth_max", "depth_max"):
                if k in extra:
                    depth_max(extra[k], where, f"features.{key}.info.{k}")
            for k in ("video.depth_min", "depth_min", "video.shift", "shift"):
                if k in extra and not is_number(extra[k]):
                    raise damaged(where, f"features.{key}.info.{k} {str(extra[k])[:40]} is not a finite number")
    for name in ("data_path", "video_path"):
        if info.get(name) is not None or name == "data_path" or any(f["dtype"] == "video" for f in feats.values()):
            template(info.get(name), where, name)
    return info


def read_info(root: Path) -> dict:
    """``root/meta/info.json`` read strictly and checked (:func:`check_info`)."""
    p = Path(root) / "meta" / "info.json"
    return check_info(strict_json(p, MAX_INFO_JSON, root), p)


def video_file(root: Path, info: dict, key: str, chunk: object, file: object, where: object) -> Path:
    """The video file of feature ``key`` at (``chunk``, ``file``): whole indices, resolved inside ``root``."""
    if not (is_int(chunk) and is_int(file) and 0 <= chunk < 10**9 and 0 <= file < 10**9):
        raise damaged(where, f"videos/{key}: chunk / file index {str(chunk)[:20]} / {str(file)[:20]} is not an index")
    rel = info["video_path"].format(video_key=key, chunk_index=int(chunk), file_index=int(file))
    return inside(root, rel, Path(root) / "meta" / "info.json", "video_path")


# ---- the spec of meta/mmds.json -----------------------------------------------------------------
def _texts(d: dict, keys: Iterable[str], where: object, prefix: str) -> None:
    for k in keys:
        if not isinstance(d.get(k), str):
            raise damaged(where, f"{prefix}{k} {str(d.get(k))[:40]} is not text")


def check_spec(spec: dict, where: object = None) -> None:
    """The spec fields that ``info``, ``view``, ``cache`` and the loader read: names are text, cameras'
    sizes within :data:`MAX_SIDE`, stream shapes bounded, a depth normaliser's ``max`` above 0 m."""
    _texts(spec, ("env", "profile"), where, "spec.")
    if not isinstance(spec.get("condition"), dict) or not isinstance(spec["condition"].get("name"), str):
        raise damaged(where, "spec.condition is not a condition with a name")
    cams = spec.get("cameras", [])
    if not isinstance(cams, list) or len(cams) > 1000:
        raise damaged(where, "spec.cameras is not a list")
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise damaged(where, f"spec.cameras[{i}] is not a camera with a name")
        for k in ("height", "width"):
            if not (is_int(c.get(k)) and 0 < c[k] <= MAX_SIDE):
                raise damaged(where, f"spec.cameras[{i}].{k} {str(c.get(k))[:40]} is not a size of 1 to "
                                     f"{MAX_SIDE} px")
        K = c.get("K")
        if K is not None and not (isinstance(K, list) and len(K) == 3 and all(
                isinstance(r, list) and len(r) == 3 and all(is_number(x) for x in r) for r in K)):
            raise damaged(where, f"spec.cameras[{i}].K is not a 3 x 3 matrix of finite numbers")
        if "fovy_deg" in c and not is_number(c["fovy_deg"]):
            raise damaged(where, f"spec.cameras[{i}].fovy_deg is not a finite number")
    for i, s in enumerate(spec.get("streams", [])):
        if not isinstance(s, dict):
            raise damaged(where, f"spec.streams[{i}] is not a stream")
        _texts(s, ("key", "modality", "dtype", "unit"), where, f"spec.streams[{i}].")
        shape(s.get("shape"), where, f"spec.streams[{i}].shape")
        if s["modality"] in ("rgb", "depth", "segmentation", "events") and max(s["shape"][-2:]) > MAX_SIDE:
            raise damaged(where, f"spec.streams[{i}].shape {s['shape']} is larger than {MAX_SIDE} px a side")
        if s.get("camera") is not None and not isinstance(s["camera"], str):
            raise damaged(where, f"spec.streams[{i}].camera is not text")
        if s.get("names") is not None and not (isinstance(s["names"], list)
                                               and all(isinstance(n, str) for n in s["names"])):
            raise damaged(where, f"spec.streams[{i}].names is not a list of text")
        norm = s.get("normaliser", {})
        if not isinstance(norm, dict):
            raise damaged(where, f"spec.streams[{i}].normaliser is not a mapping")
        if s["modality"] == "depth" and "max" in norm:
            depth_max(norm["max"], where, f"spec.streams[{i}].normaliser.max")
    enc = spec.get("depth_encoding")
    if isinstance(enc, dict) and "depth_max" in enc:
        depth_max(enc["depth_max"], where, "spec.depth_encoding.depth_max")
