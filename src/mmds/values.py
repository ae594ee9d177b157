"""Parsers of option text: ``key=value`` options and image sizes (``N`` or ``WxH``), used by the
value kinds of :mod:`mmds.kinds` and by ``--storage-option``.
At the bottom of the package: imports only :mod:`mmds.errors`."""

from __future__ import annotations

import json

from mmds.errors import MmdsError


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


def image_size(value: str) -> tuple[int, int]:
    """``84`` -> (84, 84); ``128x96`` (width x height) -> (96, 128) as (height, width)."""
    try:
        parts = [int(v) for v in value.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2) or min(parts) < 1:
        raise MmdsError(f"--size {value!r}: expected N or WxH in pixels, e.g. 84 or 128x96")
    return (parts[0], parts[0]) if len(parts) == 1 else (parts[1], parts[0])
