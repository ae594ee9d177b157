"""What an imported dataset says about itself: its streams (:class:`~mmds.spec.StreamSpec`), LeRobot
features and spec (cameras with intrinsics and tf poses) from the frozen pass-one topics, and the
alignment report (one row per mapped topic). No I/O."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from mmds.datasets import lerobot_io
from mmds.datasets.features import lerobot_features
from mmds.errors import MmdsRuntimeError
from mmds.rosimport import align, decode
from mmds.rosimport.config import ImportConfig
from mmds.rosimport.mapping import TopicMap, camera_name, stream_name
from mmds.rosimport.plan import Episode, covered
from mmds.rosimport.topics import Scan, TopicData
from mmds.spec import StreamSpec

EVENT_BINS = 5  # time bins of the event voxel grid
DEFAULT_DEPTH_MAX = 10.0  # m


def depth_max(cfg: ImportConfig, own: dict | None) -> float:
    """The depth video's range (m): ``--depth-max``, else an mmds MCAP's own, else 10 m."""
    if cfg.depth_max:
        return float(cfg.depth_max)
    if own:
        for s in own["spec"].get("streams", []):
            if s["modality"] == "depth" and "max" in s.get("normaliser", {}):
                value = s["normaliser"]["max"]
                if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value)
                                                                                        and value > 0):
                    raise MmdsRuntimeError(f"{', '.join(cfg.bags)}: the mmds.episode record's depth stream "
                                           f"{s.get('name')!r} has normaliser max {value!r} (field "
                                           "spec.streams[].normaliser.max): not a positive finite number of "
                                           "metres; give --depth-max")
                return float(value)
    return DEFAULT_DEPTH_MAX


def task_name(cfg: ImportConfig, own: dict | None) -> str:
    """The LeRobot task string: ``--task``, else an mmds MCAP's task, else the first bag's name."""
    return cfg.task or (own["spec"]["env"].split(":", 1)[-1] if own else Path(cfg.bags[0]).stem)


def _out_shape(r: TopicData) -> tuple[int, ...] | None:
    return r.image.out_shape if r.image else None


def _names(r: TopicData) -> list[str] | None:
    return list(r.lowdim.names) if r.lowdim else None


def check_bags_agree(scans: list[Scan]) -> None:
    """Refuse bag groups whose topics differ in image size, event sensor size or value names."""
    first = scans[0].topics
    for scan in scans[1:]:
        for k, r in scan.topics.items():
            ref = first.get(k, r)
            if _out_shape(r) != _out_shape(ref):
                raise MmdsRuntimeError(f"topic {k}: images are {_out_shape(ref)} in one bag and {_out_shape(r)} in "
                                       "another (--size makes them one size)")
            size, ref_size = (r.events.size if r.events else None), (ref.events.size if ref.events else None)
            if size != ref_size:
                raise MmdsRuntimeError(f"topic {k}: the event sensor is {ref_size} (height, width) in one bag and "
                                       f"{size} in another: import the bags separately")
            if _names(r) != _names(ref):
                raise MmdsRuntimeError(f"topic {k}: values {_names(ref)} in one bag and {_names(r)} in another: import "
                                       "the bags separately")


def _camera(cameras: dict[str, dict], cam: str, h: int, w: int) -> dict:
    """The spec entry of camera ``cam`` (made at ``h`` x ``w`` px when new)."""
    return cameras.setdefault(cam, {"name": cam, "id": -1, "height": h, "width": w, "topics": []})


def _sensor_streams(topics: list[TopicMap], data: Mapping[str, TopicData],
                    depth: float) -> tuple[list[StreamSpec], dict[str, dict]]:
    """The image and event streams (map order) and the cameras they come from."""
    streams: list[StreamSpec] = []
    cameras: dict[str, dict] = {}
    for t in topics:
        r, cam = data[t.topic], camera_name(t)
        if t.family == "images":
            h, w = r.image.out_shape[:2]
            _camera(cameras, cam, h, w)["topics"].append(t.topic)
            if r.image.kind == "rgb":
                streams.append(StreamSpec(t.stream, "rgb", (h, w, 3), "uint8", "intensity (0-255)",
                                          {"kind": "scale", "scale": 1 / 255}, cam))
            elif r.image.kind == "depth":
                streams.append(StreamSpec(t.stream, "depth", (h, w), "float32", "m",
                                          {"kind": "clip_scale", "min": 0.0, "max": depth}, cam))
            else:
                streams.append(StreamSpec(t.stream, "segmentation", (h, w), "int32", "label", {"kind": "none"}, cam))
        elif t.family == "events":
            h, w = r.events.size
            _camera(cameras, cam, h, w)["topics"].append(t.topic)
            streams.append(StreamSpec(t.stream, "events", (EVENT_BINS, h, w), "float32", "events (voxel)",
                                      {"kind": "event_voxel", "bins": EVENT_BINS}, cam))
    return streams, cameras


def _lowdim_names(topics: list[TopicMap], data: Mapping[str, TopicData]) -> dict[str, list[str]]:
    """stream -> its value names (topics of one stream concatenated, each prefixed by its topic)."""
    out: dict[str, list[str]] = {}
    for t in topics:
        if t.family == "lowdim":
            names = _names(data[t.topic])
            if sum(x.stream == t.stream for x in topics) > 1:
                names = [f"{stream_name(t.topic)}.{n}" for n in names]
            out.setdefault(t.stream, []).extend(names)
    return out


def _add_camera_info(cameras: dict[str, dict], topics: list[TopicMap], data: Mapping[str, TopicData],
                     tf: dict[str, list[float]], size: tuple[int, int] | None) -> None:
    """Intrinsics (scaled to ``size``, (height, width)) and the tf pose of each camera_info's camera."""
    for t in topics:
        if t.family != "camera_info":
            continue
        info = data[t.topic].camera_info
        if size and (info["height"], info["width"]) != tuple(size):
            info = decode.scale_camera_info(info, tuple(size))
        cam = _camera(cameras, camera_name(t), info["height"], info["width"])
        cam.update({k: v for k, v in info.items() if k not in ("height", "width")}, camera_info_topic=t.topic)
        for pair, pose in tf.items():
            if pair.endswith("->" + info["frame_id"]) and info["frame_id"]:
                cam["T_parent_camera"] = {"parent": pair.split("->")[0], "xyz_qxyzw": pose}


def _add_lowdim_streams(streams: list[StreamSpec], lowdim: dict[str, list[str]], own_streams: dict) -> int:
    """Append the state / physics streams (an mmds MCAP's own names where they fit); returns the
    action's dimension (0: no action stream)."""
    action_dim = 0
    for stream, names in lowdim.items():
        if own_streams.get(stream, {}).get("names") and len(own_streams[stream]["names"]) == len(names):
            names = own_streams[stream]["names"]
        if stream == "action":
            action_dim = len(names)
        elif stream in ("state", "physics"):
            streams.append(StreamSpec(stream, stream, (len(names),), "float32" if stream == "state" else "float64",
                                      own_streams.get(stream, {}).get("unit", "message units"), {"kind": "none"},
                                      None, names))
    return action_dim


def _features(streams: list[StreamSpec], lowdim: dict[str, list[str]], action_dim: int, own: dict | None) -> dict:
    """LeRobot features: the streams', action and reward only where mapped, and ``t_ns``."""
    features = lerobot_features(streams, max(action_dim, 1))
    if not action_dim:
        del features["action"]
    elif not own:  # mmds' own bags keep collect's action[i] names
        features["action"]["names"] = lowdim["action"]
    if "reward" not in lowdim:
        del features["next.reward"]
    features["t_ns"] = {"dtype": "int64", "shape": (1,), "names": None}
    return features


def describe(scans: list[Scan], topics: list[TopicMap], fps: float, own: dict | None, cfg: ImportConfig,
             depth: float) -> tuple[list[StreamSpec], dict, dict]:
    """(streams, LeRobot features, spec) of the dataset from what pass one saw (``depth``: m)."""
    check_bags_agree(scans)
    data = {k: v for s in scans for k, v in s.topics.items()}  # the last group's, where several have a topic
    own_streams = {s["key"]: s for s in own["spec"]["streams"]} if own else {}
    streams, cameras = _sensor_streams(topics, data, depth)
    lowdim = _lowdim_names(topics, data)
    tf = {k: v for t in topics if t.family == "tf" for k, v in data[t.topic].transforms.items()}
    _add_camera_info(cameras, topics, data, tf, cfg.size)
    action_dim = _add_lowdim_streams(streams, lowdim, own_streams)
    if own_streams:  # a bag mmds wrote: its streams in the collection's order
        order = list(own_streams)
        streams.sort(key=lambda st: order.index(st.key) if st.key in order else len(order))
    features = _features(streams, lowdim, action_dim, own)
    if own:
        spec = {k: v for k, v in own["spec"].items() if k not in ("streams", "fps")}
    else:
        has_events = any(s.modality == "events" for s in streams)
        spec = {"env": f"ros:{Path(cfg.bags[0]).name}", "condition": {"name": "real"}, "profile": "real",
                "cameras": list(cameras.values()), "tf": tf,
                "action": {"shape": [action_dim], "names": lowdim.get("action")} if action_dim else None,
                "events": {"representation": "voxel", "bins": EVENT_BINS} if has_events else None}
    spec.update(streams=[s.to_dict() for s in streams], fps=fps, lerobot_fps=lerobot_io.lerobot_fps(fps),
                source="ros", modalities=sorted({s.modality for s in streams}))
    spec["depth_encoding"] = lerobot_io.depth_encoding(depth)
    return streams, features, spec


def report_rows(topics: list[TopicMap], scans: list[Scan], episodes: list[Episode]) -> list[dict]:
    """The alignment report, one row per topic: messages, samples used, alignment error (mean /
    max ms), events kept, events dropped (outside every frame window or the sensor) and
    ``events_outside`` (those outside the sensor)."""
    rows = []
    for t in topics:
        row = {"topic": t.topic, "stream": t.stream, "type": t.msgtype, "messages": 0, "used": 0,
               "align": {"images": "hold", "events": "window", "lowdim": t.align}.get(t.family, "spec"),
               "events": 0, "events_dropped": 0, "events_outside": 0}
        for gi, scan in enumerate(scans):
            r = scan.topics[t.topic]
            row["messages"] += len(r.recv)
            if r.events is not None:
                spans = [ep.usage[t.topic].span for ep in episodes if ep.group == gi]
                row["used"] += len(r.recv)
                row["events_dropped"] += len(r.events.events) - covered(spans) + r.events.outside
                row["events_outside"] += r.events.outside
        errors = []
        for ep in episodes:
            use = ep.usage.get(t.topic)
            if use is not None:
                row["used"] += use.used
                row["events"] += use.events
                if t.family != "events":
                    errors.append(use.errors_ns)
        row["error"] = align.error_stats(np.concatenate(errors) if errors else np.zeros(0))
        rows.append(row)
    return rows
