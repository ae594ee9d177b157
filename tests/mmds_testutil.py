"""Helpers shared by the tests."""

import os
import struct
from pathlib import Path

import numpy as np


def run_steps(env, n: int, seed: int = 0, action: float | None = None):
    """Reset with ``seed`` and take ``n`` steps; returns the list of (obs, info) including the reset."""
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    act_rng = np.random.default_rng(seed)
    for _ in range(n):
        a = (np.full(env.action_space.shape, action, np.float32) if action is not None
             else act_rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        obs, _r, _te, _tr, info = env.step(a)
        out.append((obs, info))
    return out


def find_testdata() -> Path:
    """The real recordings the import tests read: ``tests/data`` (Apache-2.0 bags of other projects,
    sources and licenses in its README), or ``$MMDS_TESTDATA`` to test against another copy."""
    env = os.environ.get("MMDS_TESTDATA")
    return Path(env) if env else Path(__file__).resolve().parent / "data"


def evt3_reference(payloads: list[bytes]) -> np.ndarray:
    """(x, y, t_us, p) per event: a plain reading of the EVT 3.0 16-bit word format."""
    out, y, base_x, pol, t_high, t_low = [], 0, 0, 0, 0, 0
    for data in payloads:
        for (w,) in struct.iter_unpack("<H", data):
            kind, v = w >> 12, w & 0xFFF
            t = (t_high << 12) | t_low
            if kind == 0x0:  # EVT_ADDR_Y
                y = v & 0x7FF
            elif kind == 0x2:  # EVT_ADDR_X: one event
                out.append((v & 0x7FF, y, t, 1 if v >> 11 else -1))
            elif kind == 0x3:  # VECT_BASE_X
                base_x, pol = v & 0x7FF, 1 if v >> 11 else -1
            elif kind in (0x4, 0x5):  # VECT_12 / VECT_8: a validity mask from base_x
                bits = 12 if kind == 0x4 else 8
                out += [(base_x + i, y, t, pol) for i in range(bits) if v >> i & 1]
                base_x += bits
            elif kind == 0x6:
                t_low = v
            elif kind == 0x8:
                t_high = v
    return np.array(out, np.int64)


def bag_messages(bag):
    """(connection, receive time, deserialised message) of every message of a bag."""
    from mmds.rosimport.inspect import open_reader

    reader = open_reader([bag])
    try:
        for c, t, raw in reader.messages():
            yield c, t, reader.deserialize(raw, c.msgtype)
    finally:
        reader.close()
