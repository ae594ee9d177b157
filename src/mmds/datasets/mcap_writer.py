"""One ROS 2 MCAP file per episode (``ros2msg`` schemas, CDR messages), as real drivers publish.

Topics (``<cam>`` is the camera name; frames ``<cam>_color_optical_frame`` in the optical convention):

===========================================  ==============================  ========================
topic                                        type                            content
===========================================  ==============================  ========================
``/<cam>/color/image_raw``                   sensor_msgs/msg/Image           rgb8
``/<cam>/color/camera_info``                 sensor_msgs/msg/CameraInfo      K, P from MuJoCo's fovy
``/<cam>/aligned_depth_to_color/image_raw``  sensor_msgs/msg/Image           32FC1, metres
``/<cam>/segmentation/image_raw``            sensor_msgs/msg/Image           16SC1 geom ids
``/<cam>/events``                            dvs_msgs/msg/EventArray         raw events of the frame
``/joint_states``                            sensor_msgs/msg/JointState      1-dof joints (hinge, slide)
``/tf``                                      tf2_msgs/msg/TFMessage          world -> each camera
``/mmds/state``                              std_msgs/msg/Float32MultiArray  proprioception
``/mmds/physics``                            std_msgs/msg/Float64MultiArray  full physics state
``/mmds/goal``                               std_msgs/msg/Float32MultiArray  nav: goal distance, bearing
``/mmds/action``                             std_msgs/msg/Float32MultiArray  action taken at the frame
``/mmds/reward``                             std_msgs/msg/Float32            reward that followed
===========================================  ==============================  ========================

Log times are simulation time in nanoseconds. A metadata record ``mmds.episode`` holds the
episode index, seed, task, condition, frame count and the JSON spec. The file is written to
``<name>.tmp`` and renamed when complete, so every ``.mcap`` that exists is whole.

Serialisation uses rosbags' typestore (CDR); ``dvs_msgs/EventArray`` bodies are packed with
NumPy (thousands of events per frame would cost milliseconds through per-event objects) and the
tests check them against rosbags' own deserialiser.
"""

from __future__ import annotations

import json
import os
import struct
from functools import partial
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from mmds.datasets.untrusted import finite
from mmds.spec import CameraSpec

DVS_EVENT_MSG = "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n"
DVS_EVENT_ARRAY_MSG = "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"

_TYPESTORE = None


def typestore():
    """ROS 2 Humble types plus dvs_msgs (shared by the writer, the reader and tests)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        ts = get_typestore(Stores.ROS2_HUMBLE)
        types = get_types_from_msg(DVS_EVENT_MSG, "dvs_msgs/msg/Event")
        types.update(get_types_from_msg(DVS_EVENT_ARRAY_MSG, "dvs_msgs/msg/EventArray"))
        ts.register(types)
        _TYPESTORE = ts
    return _TYPESTORE


#: Every message type the writer serialises, nested ones included.
MESSAGE_TYPES = ("builtin_interfaces/msg/Time", "std_msgs/msg/Header", "sensor_msgs/msg/Image",
                 "sensor_msgs/msg/RegionOfInterest", "sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/JointState",
                 "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Transform",
                 "geometry_msgs/msg/TransformStamped", "tf2_msgs/msg/TFMessage", "std_msgs/msg/MultiArrayDimension",
                 "std_msgs/msg/MultiArrayLayout", "std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64MultiArray",
                 "std_msgs/msg/Float32", "dvs_msgs/msg/Event", "dvs_msgs/msg/EventArray")
_SCHEMAS: dict[str, bytes] = {}


def warm_up() -> None:
    """Generate rosbags' serialisers and the MCAP schema texts once per process (~0.1 s, which
    would otherwise fall on the first episode; collection calls this before forking workers)."""
    ts = typestore()
    for name in MESSAGE_TYPES:
        ts.get_msgdef(name)
        _schema(name)


def _schema(typename: str) -> bytes:
    if typename not in _SCHEMAS:
        _SCHEMAS[typename] = typestore().generate_msgdef(typename, ros_version=2)[0].encode()
    return _SCHEMAS[typename]


def pack_dvs_events(events: np.ndarray, start: int) -> bytes:
    """CDR bytes of a ``dvs_msgs/Event[]`` body (after its uint32 count) starting at payload offset ``start``.

    CDR aligns each primitive to its size from the payload start: x, y (2), ts.sec, ts.nanosec (4),
    polarity (1). ``start`` is 4-aligned (it follows the count), so event 0 is 13 bytes and every
    later event 16 (2 bytes of padding before ts, 1 after polarity).
    """
    n = len(events)
    if n == 0:
        return b""
    assert start % 4 == 0
    buf = np.zeros(13 + 16 * (n - 1), np.uint8)
    k = np.arange(n)
    x_off = np.where(k == 0, 0, 14 + 16 * (k - 1))
    ts_off = np.where(k == 0, 4, x_off + 6)

    def put(offsets: np.ndarray, values: np.ndarray) -> None:
        width = values.dtype.itemsize
        buf[(offsets[:, None] + np.arange(width)).ravel()] = np.ascontiguousarray(values).view(np.uint8)

    sec, nsec = np.divmod(events["t_ns"].astype(np.int64), 1_000_000_000)
    put(x_off, events["x"].astype("<u2"))
    put(x_off + 2, events["y"].astype("<u2"))
    put(ts_off, sec.astype("<i4"))
    put(ts_off + 4, nsec.astype("<u4"))
    buf[ts_off + 8] = events["p"] > 0
    return buf.tobytes()


def _stamp(t_ns: int):
    ts = typestore()
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _stamp_bytes(t_ns: int) -> bytes:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return struct.pack("<iI", sec, nsec)


def _header(t_ns: int, frame_id: str):
    return typestore().types["std_msgs/msg/Header"](stamp=_stamp(t_ns), frame_id=frame_id)


def _rot_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix -> (x, y, z, w)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return float(q[1]), float(q[2]), float(q[3]), float(q[0])


class EpisodeMcapWriter:
    """Writes one episode: call :meth:`write_frame` per frame, then :meth:`close` (renames into place)."""

    def __init__(self, path: Path, cameras: list[CameraSpec], joint_names: list[str], joint_qpos: list[int],
                 joint_qvel: list[int], metadata: dict, compression: str = "lz4"):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, compression=comp)
        self._w.start(profile="ros2", library="mmds")
        self.cameras = cameras
        self.joint_names, self.joint_qpos, self.joint_qvel = joint_names, joint_qpos, joint_qvel
        self.metadata = metadata
        self._schemas: dict[str, int] = {}
        self._templates: dict[str, tuple[bytes, int] | None] = {}  # topic -> (first message, payload bytes)
        self._channels: dict[str, tuple[int, str]] = {}
        self.frames = 0

    # ---- channel bookkeeping -----------------------------------------------------------
    def _channel(self, topic: str, typename: str) -> int:
        if topic not in self._channels:
            if typename not in self._schemas:
                self._schemas[typename] = self._w.register_schema(name=typename, encoding="ros2msg",
                                                                  data=_schema(typename))
            cid = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[typename])
            self._channels[topic] = (cid, typename)
        return self._channels[topic][0]

    def _write(self, topic: str, typename: str, msg, t_ns: int) -> None:
        data = typestore().serialize_cdr(msg, typename)
        self._write_raw(topic, typename, data, t_ns)

    def _write_templated(self, topic: str, typename: str, make_msg, t_ns: int, payload: np.ndarray | None,
                         stamped: bool) -> None:
        """Serialise like :meth:`_write`, but through a per-topic template after the first message.

        Messages whose only changing fields are the header stamp (bytes 4..12 of the CDR buffer:
        encapsulation header, then ``stamp.sec``, ``stamp.nanosec``) and a fixed-size trailing array
        (image data, MultiArray data) are patched into a copy of the first serialised message:
        ~20x cheaper than building message objects. The first message checks that the template
        applies; any size change falls back to rosbags' serialiser.
        """
        raw = b"" if payload is None else np.ascontiguousarray(payload).view(np.uint8).reshape(-1).tobytes()
        if topic in self._templates:
            tpl = self._templates[topic]
            if tpl is not None and len(raw) == tpl[1]:
                buf = bytearray(tpl[0])
                if stamped:
                    buf[4:12] = _stamp_bytes(t_ns)
                if raw:
                    buf[len(buf) - len(raw):] = raw
                self._write_raw(topic, typename, bytes(buf), t_ns)
                return
            self._write_raw(topic, typename, typestore().serialize_cdr(make_msg(), typename), t_ns)
            return
        data = bytes(typestore().serialize_cdr(make_msg(), typename))
        ok = data.endswith(raw) and (not stamped or data[4:12] == _stamp_bytes(t_ns))
        self._templates[topic] = (data, len(raw)) if ok else None
        self._write_raw(topic, typename, data, t_ns)

    def _write_raw(self, topic: str, typename: str, data: bytes, t_ns: int) -> None:
        cid = self._channel(topic, typename)
        self._w.add_message(channel_id=cid, log_time=int(t_ns), publish_time=int(t_ns), data=data,
                            sequence=self.frames)

    # ---- messages -----------------------------------------------------------------------
    def _image(self, arr: np.ndarray, encoding: str, t_ns: int, frame_id: str):
        T = typestore().types
        h, w = arr.shape[:2]
        data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
        return T["sensor_msgs/msg/Image"](header=_header(t_ns, frame_id), height=h, width=w, encoding=encoding,
                                          is_bigendian=0, step=data.size // h, data=data)

    def _camera_info(self, cam: CameraSpec, t_ns: int, frame_id: str):
        T = typestore().types
        K = cam.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T["sensor_msgs/msg/CameraInfo"](
            header=_header(t_ns, frame_id), height=cam.height, width=cam.width, distortion_model="plumb_bob",
            d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(), p=P.ravel(), binning_x=0, binning_y=0, roi=roi)

    def _events(self, cam: CameraSpec, events: np.ndarray, t_ns: int, frame_id: str) -> bytes:
        T = typestore().types
        empty = T["dvs_msgs/msg/EventArray"](header=_header(t_ns, frame_id), height=cam.height, width=cam.width,
                                             events=[])
        head = bytearray(typestore().serialize_cdr(empty, "dvs_msgs/msg/EventArray"))
        head[-4:] = np.uint32(len(events)).tobytes()  # the sequence count is the last field
        return bytes(head) + pack_dvs_events(events, start=len(head) - 4)

    def _float_array(self, typename: str, values: np.ndarray, label: str):
        T = typestore().types
        dim = T["std_msgs/msg/MultiArrayDimension"](label=label, size=len(values), stride=len(values))
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
        dtype = np.float64 if "Float64" in typename else np.float32
        return T[typename](layout=layout, data=np.asarray(values, dtype))

    def write_frame(self, obs: dict, raw_events: dict, action: np.ndarray, reward: float, t_ns: int,
                    extrinsics: dict[str, np.ndarray]) -> None:
        """Write every topic for one frame recorded at simulation time ``t_ns``."""
        T = typestore().types
        transforms = []
        for cam in self.cameras:
            frame_id = f"{cam.name}_color_optical_frame"
            for key, topic, encoding, dtype in (
                    (f"images.{cam.name}", f"/{cam.name}/color/image_raw", "rgb8", np.uint8),
                    (f"images.{cam.name}_depth", f"/{cam.name}/aligned_depth_to_color/image_raw", "32FC1", np.float32),
                    (f"segmentation.{cam.name}", f"/{cam.name}/segmentation/image_raw", "16SC1", np.int16)):
                if key in obs:
                    img = np.ascontiguousarray(obs[key], dtype=dtype)
                    self._write_templated(topic, "sensor_msgs/msg/Image",
                                          partial(self._image, img, encoding, t_ns, frame_id), t_ns, img, stamped=True)
            self._write_templated(f"/{cam.name}/color/camera_info", "sensor_msgs/msg/CameraInfo",
                                  partial(self._camera_info, cam, t_ns, frame_id), t_ns, None, stamped=True)
            if cam.name in raw_events:
                self._write_raw(f"/{cam.name}/events", "dvs_msgs/msg/EventArray",
                                self._events(cam, raw_events[cam.name], t_ns, frame_id), t_ns)
            if cam.name in extrinsics:
                Tw = extrinsics[cam.name]
                x, y, z, w = _rot_to_quat(Tw[:3, :3])
                tf = T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=float(Tw[0, 3]), y=float(Tw[1, 3]), z=float(Tw[2, 3])),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
                transforms.append(T["geometry_msgs/msg/TransformStamped"](header=_header(t_ns, "world"),
                                                                          child_frame_id=frame_id, transform=tf))
        if transforms:
            self._write("/tf", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=transforms), t_ns)
        phys = obs["physics"]
        if self.joint_names:
            js = T["sensor_msgs/msg/JointState"](header=_header(t_ns, "world"), name=self.joint_names,
                                                 position=phys[self.joint_qpos].astype(np.float64),
                                                 velocity=phys[self.joint_qvel].astype(np.float64),
                                                 effort=np.zeros(0))
            self._write("/joint_states", "sensor_msgs/msg/JointState", js, t_ns)
        arrays = [("/mmds/state", "std_msgs/msg/Float32MultiArray", obs.get("state"), "state"),
                  ("/mmds/physics", "std_msgs/msg/Float64MultiArray", phys, "physics"),
                  ("/mmds/goal", "std_msgs/msg/Float32MultiArray", obs.get("goal"), "goal"),
                  ("/mmds/action", "std_msgs/msg/Float32MultiArray", action, "action")]
        for topic, typename, values, label in arrays:
            if values is not None:
                values = np.asarray(values, np.float64 if "Float64" in typename else np.float32).ravel()
                self._write_templated(topic, typename, partial(self._float_array, typename, values, label),
                                      t_ns, values, stamped=False)
        self._write_templated("/mmds/reward", "std_msgs/msg/Float32",
                              lambda: T["std_msgs/msg/Float32"](data=float(reward)), t_ns,
                              np.array([reward], np.float32), stamped=False)
        self.frames += 1

    def close(self) -> int:
        """Finish the file (summary, metadata) and rename it into place; returns its size in bytes."""
        # strict JSON: a non-finite number (a noise-free sensor's full_well) is written as null
        meta = {k: v if isinstance(v, str) else json.dumps(finite(v), allow_nan=False)
                for k, v in self.metadata.items()}
        meta["frames"] = str(self.frames)
        self._w.add_metadata("mmds.episode", meta)
        self._w.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self.tmp, self.path)
        return self.path.stat().st_size

    def abort(self) -> None:
        """Drop the unfinished file (closing may itself fail on a full disk)."""
        try:
            if not self._fh.closed:
                self._fh.close()
        except OSError:
            pass
        self.tmp.unlink(missing_ok=True)


def joint_layout(physics) -> tuple[list[str], list[int], list[int]]:
    """Names and state indices (into ``physics.get_state()``) of the model's 1-dof joints."""
    import mujoco

    m = physics.model
    names, qpos, qvel = [], [], []
    for j in range(m.njnt):
        if int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            names.append(m.id2name(j, "joint") or f"joint{j}")
            qpos.append(int(m.jnt_qposadr[j]))
            qvel.append(int(m.nq + m.jnt_dofadr[j]))
    return names, qpos, qvel
