"""Parsers of option values shared by the command line, ``--config`` files and sweep files:
comma lists, ``key=value`` options, frame counts (``100k``) and image sizes (``N`` or ``WxH``).
At the bottom of the package: imports only :mod:`mmds.errors`."""

from __future__ import annotations

import json

from mmds.errors import MmdsError


def csv(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


def options(pairs: list[str]) -> dict:
    """``key=value`` options; values parsed as JSON where they can be (numbers, booleans, lists)."""
    parsed = {}
    for pair in pairs:
        if "=" not in pair:
            raise MmdsError(f"--option {pair!r}: expected key=value (e.g. --option queue_size=4096)")
        key, value = pair.split("=", 1)
        try:
            parsed[key.strip().replace("-", "_")] = json.loads(value)
        except ValueError:
            parsed[key.strip().replace("-", "_")] = value
    return parsed


def storage_options(pairs: list[str]) -> dict:
    opts = options(pairs)
    if "endpoint_url" in opts:  # s3fs takes it inside client_kwargs
        opts.setdefault("client_kwargs", {})["endpoint_url"] = opts.pop("endpoint_url")
    return opts


def frames(value: str) -> int:
    """``100k`` / ``1.5M`` / ``20000`` -> frames."""
    v = str(value).strip().lower().replace("_", "")
    mult = {"k": 1_000, "m": 1_000_000}.get(v[-1:], 1)
    try:
        n = float(v[:-1] if mult > 1 else v) * mult
    except ValueError:
        raise MmdsError(f"--frames {value!r}: expected a number such as 100k, 500000 or 1M") from None
    return int(n)


def image_size(value: str) -> tuple[int, int]:
    """``84`` -> (84, 84); ``128x96`` (width x height) -> (96, 128) as (height, width)."""
    try:
        parts = [int(v) for v in value.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2) or min(parts) < 1:
        raise MmdsError(f"--size {value!r}: expected N or WxH in pixels, e.g. 84 or 128x96")
    return (parts[0], parts[0]) if len(parts) == 1 else (parts[1], parts[0])
