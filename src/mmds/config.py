"""One way to build a configuration: each config dataclass owns its defaults, help text, value
kinds and ``check()``, and every source builds it through the same constructor.

::

    @dataclass
    class CollectConfig:
        episodes: int = opt(10, "Episodes to record (the total, when resuming).")
        size: int | tuple[int, int] | None = opt(None, "Image size: N or WxH pixels.", kind=SIZE)
        def check(self) -> CollectConfig: ...

    from_dict(CollectConfig, {"episodes": "20", "size": "160x128"}, "--config c.yaml")
    @command(CollectConfig) def collect(cfg, ...): ...   # mmds.cli.options: Typer options from the fields

The command line (:func:`mmds.cli.options.command`), ``--config`` files, sweep files and ``--resume`` all end in
:func:`from_dict`, so a misspelt key, a value of the wrong kind or a bad value gets the same
one-line :class:`~mmds.errors.MmdsError` wherever it comes from. ``None`` is "the default of the
task or method" in every config. Value kinds: whole numbers, numbers, text, true / false, frame
counts (``100k``), image sizes (``N`` or ``WxH``), comma lists (``rgb,depth`` or a YAML list),
``key=value`` options (repeatable, or a mapping), and nested models (lists of them, bounded) for
the JSON files mmds reads back.

Why not pydantic or draccus (both in the lock): the work here is mmds' own value kinds and one-line
messages, which both would need as custom validators anyway; pydantic's models are not the plain
dataclasses the rest of the code copies with ``dataclasses.replace``, and its errors are multi-line
reports; draccus builds argparse parsers, not the Typer commands mmds has. Plain dataclasses plus
this module (imports nothing heavy) keep ``mmds --help`` fast.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.kinds import BOOL, CSV, FLOAT, FLOATS, INT, INTS, KV, MAX_ITEMS, PLAIN, SIZE, STR, Bad, Kind


@dataclass(frozen=True)
class Opt:
    """What :func:`opt` records on a field."""

    help: str
    kind: Kind | None = None  # None: from the annotation
    flag: str | None = None  # the command-line name (default: --field-name)
    cli: bool = True  # offered on the command line
    argument: bool = False  # a positional argument (required when the field has no default)
    bounds: tuple[float | None, float | None] | None = None  # numbers: (low, high), inclusive
    max_items: int | None = None  # lists of nested models
    key: str | None = None  # the name in files where it is no Python name (``import``)


def opt(default: Any = dataclasses.MISSING, help: str = "", **kw) -> Any:  # noqa: A002 - Typer's word
    """A config field with its default, help text and kind (see :class:`Opt`)."""
    meta = {"mmds": Opt(help, **kw)}
    if isinstance(default, dict | list | set):
        return field(default_factory=functools.partial(copy.deepcopy, default), metadata=meta)
    return field(default=default, metadata=meta)


# ---- fields and their kinds -----------------------------------------------------------------------
@dataclass(frozen=True)
class Spec:
    """One field as the constructors see it."""

    name: str
    kind: Kind | None  # None: a nested model (``model``) or a list of them
    optional: bool
    default: Any
    opt: Opt
    model: type | None = None
    many: bool = False  # a list of ``model``

    @property
    def flag(self) -> str:
        return self.opt.flag or "--" + self.name.replace("_", "-")

    @property
    def required(self) -> bool:
        return self.default is dataclasses.MISSING


def _kind_of(tp) -> tuple[Kind | None, bool, type | None, bool]:
    """(kind, optional, nested model, list of models) of an annotation."""
    optional = False
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        if len(args) == 2 and int in args and any(typing.get_origin(a) is tuple for a in args):
            return SIZE, optional, None, False
        tp = args[0] if len(args) == 1 else tp
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return None, optional, tp, False
    if origin is list and typing.get_args(tp) and dataclasses.is_dataclass(typing.get_args(tp)[0]):
        return None, optional, typing.get_args(tp)[0], True
    simple = {int: INT, float: FLOAT, str: STR, bool: BOOL, dict: KV}
    if tp in simple:
        return simple[tp], optional, None, False
    if origin is tuple:  # tuple[str, ...] a comma list; tuples of numbers read as numbers
        items = {a for a in typing.get_args(tp) if a is not Ellipsis}
        kind = FLOATS if items and items <= {float, int} and float in items else INTS if items == {int} else CSV
        return kind, optional, None, False
    if origin is dict:
        return KV, optional, None, False
    return PLAIN, optional, None, False


@functools.cache
def specs(cls: type) -> tuple[Spec, ...]:
    """The fields of config ``cls`` (a dataclass), with kinds from their annotations or :func:`opt`."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        o = f.metadata.get("mmds") or Opt("")
        kind, optional, model, many = _kind_of(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
        out.append(Spec(f.name, o.kind or kind, optional, default, o, model, many))
    return tuple(out)


def _label(cls: type) -> str:
    return getattr(cls, "LABEL", cls.__name__)


# ---- from a mapping -------------------------------------------------------------------------------
def parse_value(s: Spec, value: Any, key: str, where: str) -> Any:
    """``value`` read as field ``s`` (``key``: how the source named it), or a one-line MmdsError."""
    at = f"{where}: {key}" if where else key
    if value is None and (s.optional or s.default is None):
        return None
    if s.model is not None:
        if s.many:
            limit = s.opt.max_items or MAX_ITEMS
            if not isinstance(value, list) or len(value) > limit:
                raise MmdsError(f"{at}: expected a list of at most {limit} entries, got {_show(value)}")
            return [from_dict(s.model, v, f"{at}[{i}]", check=False) for i, v in enumerate(value)]
        return from_dict(s.model, value, at, check=False)
    try:
        v = s.kind.parse(value)
    except Bad as exc:
        extra = f" ({exc})" if str(exc) else ""
        raise MmdsError(f"{at}: expected {s.kind.expected}, got {_show(value)}{extra}") from None
    lo, hi = s.opt.bounds or (None, None)
    if isinstance(v, int | float) and not isinstance(v, bool):
        if lo is not None and v < lo:
            raise MmdsError(f"{at} must be at least {lo}, got {v}")
        if hi is not None and v > hi:
            raise MmdsError(f"{at} must be at most {hi}, got {v}")
    return v


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:79] + "…"


def parse_values(cls: type, data: Any, where: str = "", owned: tuple[str, ...] = (), label: str = "") -> dict:
    """The typed keyword arguments of ``cls`` in ``data`` (keys with ``-`` or ``_``; ``owned``: keys
    the caller sets itself, refused here)."""
    at = f"{where}: " if where else ""
    if not isinstance(data, Mapping):
        raise MmdsError(f"{at}expected a mapping of option names to values, got {_show(data)}")
    mine = [s for s in specs(cls) if s.name not in owned]
    by_name = {s.flag.removeprefix("--").replace("-", "_"): s for s in mine if not s.opt.argument}
    by_name |= {(s.opt.key or s.name): s for s in mine}  # the field's name, or its command-line name
    out = {}
    for key, value in data.items():
        name = str(key).replace("-", "_") if isinstance(key, str) else None
        s = by_name.get(name)
        name = s.name if s is not None else name
        if s is None:
            known = ", ".join(sorted(s.opt.key or s.name for s in mine))
            raise MmdsError(f"{at}unknown option {_show(key)} for {label or _label(cls)}: choose from {known}")
        if name in out:
            raise MmdsError(f"{at}option {name} is given twice")
        out[name] = parse_value(s, value, str(key), where)
    return out


def from_dict(cls: type, data: Any, where: str = "", /, *, owned: tuple[str, ...] = (), check: bool = True,
              label: str = "", **fixed) -> Any:
    """``cls`` built from ``data`` (every key known, every value of its kind), plus ``fixed`` values
    the caller sets itself; then its ``check()`` (errors prefixed with ``where``) unless ``check`` is
    False."""
    kw = parse_values(cls, data, where, owned, label) | fixed
    missing = [s.name for s in specs(cls) if s.required and s.name not in kw]
    if missing:
        raise MmdsError(f"{where + ': ' if where else ''}{missing[0]} is required")
    cfg = cls(**kw)
    return checked(cfg, where) if check else cfg


def checked(cfg: Any, where: str = "") -> Any:
    """``cfg.check()`` with its error prefixed by ``where``; returns ``cfg``."""
    if hasattr(cfg, "check"):
        try:
            cfg.check()
        except MmdsError as exc:
            if not where:
                raise
            raise type(exc)(f"{where}: {exc}") from None
    return cfg


def check_fields(cfg: Any) -> None:
    """Every field of ``cfg`` of its kind and within its bounds, also for a config built directly in
    Python rather than through :func:`from_dict` (values are normalised: lists to tuples, ...)."""
    for s in specs(type(cfg)):
        if s.model is None:
            object.__setattr__(cfg, s.name, parse_value(s, getattr(cfg, s.name), s.flag, ""))


def to_dict(cfg: Any) -> dict:
    """A JSON-ready mapping of ``cfg`` (tuples as lists, nested models as mappings)."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {(f.metadata.get("mmds") or Opt("")).key or f.name: plain(getattr(v, f.name))
                    for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def read_saved(cls: type, path: Path, key: str = "config") -> Any:
    """The ``key`` entry of the JSON file ``path`` that mmds wrote (a run's ``config.json``, a
    collection's ``collect.json``) read back as ``cls``: a damaged or hand-edited file is one
    :class:`~mmds.errors.MmdsRuntimeError` line naming the field."""
    try:
        data = json.loads(Path(path).read_bytes())
    except (OSError, ValueError, RecursionError) as exc:
        raise MmdsRuntimeError(f"{path}: not readable JSON ({type(exc).__name__}): it was damaged; start a new "
                               "--out") from None
    try:
        return from_dict(cls, data.get(key) if isinstance(data, dict) else None, f"{path}: {key}", check=False)
    except MmdsError as exc:
        raise MmdsRuntimeError(f"{exc}: it was damaged or written by hand; start a new --out") from None
