"""Value kinds of configuration fields: how a whole number, a frame count (``100k``), an image size
(``N`` or ``WxH``), a comma list, ``key=value`` options or a JSON-like value is read from text (the
command line) or from parsed YAML / JSON, bounded in size. At the bottom of the package (see
:mod:`mmds.config`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from mmds.errors import MmdsError
from mmds.values import image_size
from mmds.values import options as parse_options

MAX_TEXT = 4096  # characters of a text value
MAX_ITEMS = 1024  # entries of a list or mapping value (nested models may set their own)


class Bad(Exception):
    """A value of the wrong kind; the message says what was expected."""


@dataclass(frozen=True)
class Kind:
    """How one kind of value is read from text (the command line) or from parsed YAML / JSON."""

    name: str
    expected: str  # "a whole number", ... (for messages)
    metavar: str
    parse: Callable[[Any], Any]
    show: Callable[[Any], str] = str  # a default as the command line writes it
    repeat: bool = False  # a repeatable command-line option (list of strings)


def _whole(v) -> int | None:
    """An int, or a float with no fraction, as an int (not a bool); None for anything else."""
    if isinstance(v, bool):
        raise Bad
    if isinstance(v, int):
        return v
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return None


def _int(v):
    n = _whole(v)
    if n is not None:
        return n
    if isinstance(v, str) and v.strip().lstrip("+-").isdigit() and len(v) < 40:
        return int(v)
    raise Bad


def _float(v):
    if isinstance(v, bool):
        raise Bad
    if isinstance(v, int | float):
        x = float(v)
    elif isinstance(v, str) and len(v) < 60:
        try:
            x = float(v)
        except ValueError:
            raise Bad from None
    else:
        raise Bad
    if not math.isfinite(x):
        raise Bad
    return x


def _str(v):
    if not isinstance(v, str):
        raise Bad
    if len(v) > MAX_TEXT or "\x00" in v:
        raise Bad
    return v


def _bool(v):
    if isinstance(v, bool):
        return v
    if isinstance(v, str) and v.lower() in ("true", "false"):
        return v.lower() == "true"
    raise Bad


def _frames(v):
    """``100k`` / ``1.5M`` / ``20000`` / 20000 -> 20000 frames."""
    n = _whole(v)
    if n is not None:
        return n
    if not isinstance(v, str) or len(v) > 40:
        raise Bad
    s = v.strip().lower().replace("_", "")
    mult = {"k": 1_000, "m": 1_000_000}.get(s[-1:], 1)
    try:
        n = float(s[:-1] if mult > 1 else s) * mult
    except ValueError:
        raise Bad from None
    if not math.isfinite(n) or not n.is_integer():
        raise Bad
    return int(n)


def _size(v):
    """84 / ``84`` -> 84; ``128x96`` (width x height) or [96, 128] (height, width) -> (96, 128)."""
    if isinstance(v, bool):
        raise Bad
    if isinstance(v, int):
        hw = (v, v)
    elif isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                             for x in v):
        hw = (int(v[0]), int(v[1]))
    elif isinstance(v, str) and len(v) < 40:
        try:
            hw = image_size(v)
        except MmdsError:
            raise Bad from None
    else:
        raise Bad
    if min(hw) < 1 or max(hw) > 16384:
        raise Bad
    return hw[0] if hw[0] == hw[1] else hw


def _size_hw(v):
    """As :func:`_size`, always as (height, width)."""
    v = _size(v)
    return (v, v) if isinstance(v, int) else v


def _show_size(v) -> str:
    return str(v) if isinstance(v, int) else f"{v[1]}x{v[0]}"


def _csv(v):
    if isinstance(v, str):
        items = [x.strip() for x in v.split(",") if x.strip()]
    elif isinstance(v, list | tuple):
        items = [_str(x) if isinstance(x, str) else _scalar_text(x) for x in v]
    else:
        raise Bad
    if len(items) > MAX_ITEMS:
        raise Bad
    return tuple(_str(x) for x in items)


def _floats(v):
    """``0.2,1.0`` or [0.2, 1.0] -> (0.2, 1.0)."""
    items = v.split(",") if isinstance(v, str) else v
    if not isinstance(items, list | tuple) or len(items) > MAX_ITEMS:
        raise Bad
    return tuple(_float(x.strip() if isinstance(x, str) else x) for x in items)


def _ints(v):
    """``1,2`` or [1, 2] -> (1, 2)."""
    items = v.split(",") if isinstance(v, str) else v
    if not isinstance(items, list | tuple) or len(items) > MAX_ITEMS:
        raise Bad
    return tuple(_int(x.strip() if isinstance(x, str) else x) for x in items)


def _scalar_text(x) -> str:
    if isinstance(x, bool) or not isinstance(x, int | float | str):
        raise Bad
    return str(x)


def _plain(v, depth: int = 0):
    """A JSON-like value (scalars, lists, string-keyed mappings), bounded in size and depth."""
    if v is None or isinstance(v, bool | int | str):
        if isinstance(v, str) and len(v) > MAX_TEXT:
            raise Bad
        return v
    if isinstance(v, float):  # inf is data here (a sensor without saturation writes full_well: Infinity)
        return v
    if depth >= 10:
        raise Bad
    if isinstance(v, list | tuple) and len(v) <= MAX_ITEMS:
        return [_plain(x, depth + 1) for x in v]
    if isinstance(v, Mapping) and len(v) <= MAX_ITEMS and all(isinstance(k, str) for k in v):
        return {k: _plain(x, depth + 1) for k, x in v.items()}
    raise Bad


def _kv(v):
    """``key=value`` strings (values read as JSON where they can be) or a mapping -> dict."""
    if isinstance(v, str):
        v = [v]
    if isinstance(v, list | tuple):
        if not all(isinstance(x, str) for x in v) or len(v) > MAX_ITEMS:
            raise Bad
        try:
            v = parse_options(list(v))
        except MmdsError:
            raise Bad from None
    if not isinstance(v, Mapping):
        raise Bad
    return {str(k).replace("-", "_"): _plain(x, 1) for k, x in v.items()}


def _show_kv(v) -> str:
    return ", ".join(f"{k}={x}" for k, x in v.items()) if v else ""


def _json_int(v):
    if isinstance(v, bool) or not isinstance(v, int):
        raise Bad
    return v


def _json_bool(v):
    if not isinstance(v, bool):
        raise Bad
    return v


def _json_strs(v):
    if not isinstance(v, list | tuple) or len(v) > MAX_ITEMS:
        raise Bad
    return tuple(_str(x) for x in v)


#: strict kinds for files mmds wrote itself (JSON read back): the value's own JSON type only
JSON_INT = Kind("int", "a whole number", "INT", _json_int)
JSON_BOOL = Kind("bool", "true or false", "", _json_bool)
JSON_STRS = Kind("strs", "a list of strings", "", _json_strs)
INT = Kind("int", "a whole number", "INT", _int)
FLOAT = Kind("float", "a number", "NUMBER", _float)
STR = Kind("str", "text", "TEXT", _str)
BOOL = Kind("bool", "true or false", "", _bool)
FRAMES = Kind("frames", "a frame count such as 100k, 500000 or 1M", "FRAMES", _frames)
SIZE = Kind("size", "N or WxH pixels, e.g. 84 or 160x128", "N|WxH", _size, _show_size)
SIZE_HW = Kind("size", "N or WxH pixels, e.g. 84 or 160x128", "N|WxH", _size_hw, _show_size)
CSV = Kind("csv", "a comma-separated list (or a list)", "A,B", _csv, lambda v: ",".join(v))
FLOATS = Kind("floats", "comma-separated numbers (or a list)", "X,Y", _floats, lambda v: ",".join(map(str, v)))
INTS = Kind("ints", "comma-separated whole numbers (or a list)", "N,M", _ints, lambda v: ",".join(map(str, v)))
KV = Kind("kv", "key=value options (or a mapping)", "KEY=VALUE", _kv, _show_kv, repeat=True)
PLAIN = Kind("plain", "a JSON-like value", "JSON", _plain)
