"""One way to build a configuration: each config dataclass owns its defaults, help text, value
kinds and ``check()``, and every source builds it through the same constructor.

::

    @dataclass
    class CollectConfig:
        episodes: int = opt(10, "Episodes to record (the total, when resuming).")
        size: int | tuple[int, int] | None = opt(None, "Image size: N or WxH pixels.", kind=SIZE)
        def check(self) -> CollectConfig: ...

    from_dict(CollectConfig, {"episodes": "20", "size": "160x128"}, where="--config c.yaml")
    @command(CollectConfig) def collect(cfg: CollectConfig, ...): ...   # Typer options made from the fields

The command line (:func:`command`), ``--config`` files, sweep files and ``--resume`` all end in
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
import inspect
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any

from mmds.errors import MmdsError
from mmds.userfiles import read_config_file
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


def _int(v):
    if isinstance(v, bool):
        raise Bad
    if isinstance(v, int):
        return v
    if isinstance(v, float) and v.is_integer():
        return int(v)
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
    if isinstance(v, bool):
        raise Bad
    if isinstance(v, int):
        return v
    if isinstance(v, float) and v.is_integer():
        return int(v)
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
            parts = [int(x) for x in v.lower().split("x")]
        except ValueError:
            raise Bad from None
        if len(parts) not in (1, 2):
            raise Bad
        hw = (parts[0], parts[0]) if len(parts) == 1 else (parts[1], parts[0])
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
KV = Kind("kv", "key=value options (or a mapping)", "KEY=VALUE", _kv, _show_kv, repeat=True)
PLAIN = Kind("plain", "a JSON-like value", "JSON", _plain)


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
    if origin is tuple:
        return CSV, optional, None, False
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


def parse_values(cls: type, data: Any, where: str = "", owned: tuple[str, ...] = ()) -> dict:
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
            raise MmdsError(f"{at}unknown option {_show(key)} for {_label(cls)}: choose from {known}")
        if name in out:
            raise MmdsError(f"{at}option {name} is given twice")
        out[name] = parse_value(s, value, str(key), where)
    return out


def from_dict(cls: type, data: Any, where: str = "", *, owned: tuple[str, ...] = (), check: bool = True,
              **fixed) -> Any:
    """``cls`` built from ``data`` (every key known, every value of its kind), plus ``fixed`` values
    the caller sets itself; then its ``check()`` (errors prefixed with ``where``) unless ``check`` is
    False."""
    kw = parse_values(cls, data, where, owned) | fixed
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


# ---- from the command line ------------------------------------------------------------------------
def _parameter(s: Spec) -> inspect.Parameter:
    """The Typer parameter of field ``s``: text on the command line (parsed by :func:`parse_value`,
    so its errors are the same as a file's), a flag for true / false, repeatable for key=value."""
    import typer  # the CLI's own dependency; configs are also built where Typer is never loaded

    o = s.opt
    shown = "" if s.required or s.default in (None, (), {}, "") else s.kind.show(s.default)
    if o.argument and s.kind is CSV:  # positional values, one or more
        ann, default = list[str], ... if s.required else None
    elif s.kind is BOOL:
        ann, default = bool, bool(s.default) if not s.required else False
    elif s.kind.repeat:
        ann, default = list[str], []
    else:  # text, parsed by the kind: the default is shown as written, and is not a value (see build_from_cli)
        ann, default = str, (shown or None) if not s.required else ...
    help_text = o.help
    if o.argument:
        param = typer.Argument(help=help_text, show_default=shown or False, metavar=s.name.upper())
    else:
        names = (o.flag or s.flag,)
        if s.kind is BOOL and default:  # a flag that is on unless turned off
            names = (f"{names[0]}/--no-{names[0].removeprefix('--')}",)
        param = typer.Option(*names, help=help_text, show_default=bool(shown) if s.kind is not BOOL else bool(default),
                             metavar=s.kind.metavar or None)
    return inspect.Parameter(s.name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=Annotated[ann, param])


def command(cls: type, *, exclude: tuple[str, ...] = (), where: str = "") -> Callable:
    """Decorate a Typer command ``fn(cfg, **rest)``: its options become ``cls``'s fields (help,
    defaults and kinds from the config) beside ``fn``'s own parameters (``rest``: ``--json`` ...).
    The values given on the command line, over those of ``--config FILE`` when ``fn`` has a
    ``config`` parameter, build ``cfg`` with :func:`from_dict` (not checked: the library call that
    receives it checks it once)."""
    fields_ = [s for s in specs(cls) if s.opt.cli and s.name not in exclude]
    names = {s.name for s in fields_}

    def deco(fn: Callable) -> Callable:
        hints = typing.get_type_hints(fn, include_extras=True)  # the command's own options, resolved in its module
        own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=hints.get(name, p.annotation))
               for name, p in inspect.signature(fn).parameters.items() if name != "cfg"]
        clash = names & {p.name for p in own}
        if clash:
            raise TypeError(f"{fn.__name__}: parameters {sorted(clash)} are also config fields")

        @functools.wraps(fn)
        def wrapper(**kw):
            cfg = build_from_cli(cls, {n: kw.pop(n) for n in names}, kw.get("config") or "")
            return fn(cfg, **kw)

        args = [_parameter(s) for s in fields_ if s.opt.argument]
        opts = [_parameter(s) for s in fields_ if not s.opt.argument]
        wrapper.__signature__ = inspect.Signature([*args, *opts, *own])
        wrapper.__annotations__ = {p.name: p.annotation for p in wrapper.__signature__.parameters.values()}
        del wrapper.__wrapped__  # Typer must read the signature above, not fn's
        return wrapper

    return deco


def build_from_cli(cls: type, values: dict, config_file: str = "") -> Any:
    """``cls`` from the options given on the command line (those left at their defaults are not
    values), over the values of ``config_file`` (a YAML / TOML mapping) when given."""
    from typer._click.core import ParameterSource  # Typer's own click: the CLI is loaded already
    from typer._click.globals import get_current_context

    ctx = get_current_context(silent=True)
    by_name = {s.name: s for s in specs(cls)}
    given = {}
    for name, value in values.items():
        source = ctx.get_parameter_source(name) if ctx is not None else ParameterSource.COMMANDLINE
        if source in (ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP, None):
            continue
        given[name] = value
    kw = {}
    if config_file:
        kw = parse_values(cls, read_config_file(config_file), f"--config {config_file}")
    for name, value in given.items():
        kw[name] = parse_value(by_name[name], value, by_name[name].flag, "")
    return from_dict(cls, {}, check=False, **kw)
