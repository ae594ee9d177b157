"""Files users write by hand: ``--config`` files (YAML or TOML mappings of option names to values), sweep
files, import maps. YAML is read by :func:`load_yaml`: ``yaml.safe_load``'s rules (no Python objects) and
bounds — no anchors or aliases (a few hundred bytes of them expand to gigabytes), at most
:data:`MAX_YAML_BYTES` of text, :data:`MAX_YAML_NODES` values and :data:`MAX_YAML_DEPTH` levels — into plain
data that :mod:`mmds.config` checks."""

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
            data = load_yaml(text, f"--config {p}") or {}
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001 - yaml / toml / decode errors
        raise MmdsError(f"--config {p}: cannot parse ({str(exc).splitlines()[0] if str(exc) else exc})") from None
    if not isinstance(data, dict):
        raise MmdsError(f"--config {p}: expected a mapping of option names to values")
    return data


MAX_YAML_BYTES = 1 << 20  # 1 MiB of text: a config, sweep file or import map is a page or two
MAX_YAML_NODES = 100_000  # values (scalars, lists, mappings) in one document
MAX_YAML_DEPTH = 32  # nesting levels


def load_yaml(text: str, where: str):
    """One YAML document as plain data, bounded (module docstring); a one-line MmdsError naming ``where``
    for anchors / aliases, an oversize or too deep document, and for YAML that does not parse."""
    import yaml  # only when a file is read: PyYAML adds ~0.15 s to every command's start
    from yaml.events import AliasEvent, CollectionStartEvent, ScalarEvent

    if len(text) > MAX_YAML_BYTES:
        raise MmdsError(f"{where}: {len(text)} characters, more than the {MAX_YAML_BYTES} a YAML file here may hold")

    class Loader(yaml.SafeLoader):
        nodes = depth = 0

        def compose_node(self, parent, index):
            ev = self.peek_event()
            if isinstance(ev, AliasEvent) or (isinstance(ev, ScalarEvent | CollectionStartEvent) and ev.anchor):
                raise MmdsError(f"{where}: YAML anchors and aliases (&name, *name) are not accepted: write the "
                                "values out")
            self.nodes += 1
            if self.nodes > MAX_YAML_NODES:
                raise MmdsError(f"{where}: more than {MAX_YAML_NODES} values in one YAML document")
            self.depth += 1
            if self.depth > MAX_YAML_DEPTH:
                raise MmdsError(f"{where}: YAML nested more than {MAX_YAML_DEPTH} levels deep")
            try:
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

    loader = None
    try:
        loader = Loader(text)  # its reader refuses control characters already here
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise MmdsError(f"{where}: not valid YAML ({str(exc).splitlines()[0] if str(exc) else exc})") from None
    finally:
        if loader is not None:
            loader.dispose()
