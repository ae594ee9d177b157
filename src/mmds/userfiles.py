"""Files users write by hand: ``--config`` files (YAML or TOML mappings of option names to values).
Read with ``yaml.safe_load`` (no Python objects) into plain data that :mod:`mmds.config` checks."""

from __future__ import annotations

import tomllib
from pathlib import Path

from mmds.errors import MmdsError


def read_config_file(path: str | Path) -> dict:
    """A YAML or TOML mapping of option names to values."""
    p = Path(path)
    if not p.is_file():
        raise MmdsError(f"--config {p}: no such file")
    try:
        text = p.read_text()
        if p.suffix == ".toml":
            data = tomllib.loads(text)
        else:
            import yaml  # only when a file is read: PyYAML adds ~0.15 s to every command's start

            data = yaml.safe_load(text) or {}
    except Exception as exc:  # noqa: BLE001 - yaml / toml / decode errors
        raise MmdsError(f"--config {p}: cannot parse ({str(exc).splitlines()[0] if str(exc) else exc})") from None
    if not isinstance(data, dict):
        raise MmdsError(f"--config {p}: expected a mapping of option names to values")
    return data
