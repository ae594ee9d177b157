"""Typer options made from a config's fields (:func:`command`): help, defaults and kinds come from
the config, values go through :func:`mmds.config.parse_value` like a file's, so the command line
gives the same one-line errors as ``--config`` files and sweep files."""

from __future__ import annotations

import functools
import inspect
import typing
from collections.abc import Callable
from typing import Annotated, Any

import typer
from typer._click.core import ParameterSource  # Typer's own click
from typer._click.globals import get_current_context

from mmds.config import Spec, from_dict, parse_value, parse_values, specs
from mmds.errors import MmdsError
from mmds.kinds import BOOL, CSV
from mmds.userfiles import read_config_file


def _parameter(s: Spec) -> inspect.Parameter:
    """The Typer parameter of field ``s``: text on the command line (parsed by :func:`parse_value`,
    so its errors are the same as a file's), a flag for true / false, repeatable for key=value."""
    o = s.opt
    shown = "" if s.required or s.default in (None, (), {}, "") else s.kind.show(s.default)
    if o.argument:  # positional, or from the --config file: build_from_cli says when it is in neither
        ann, default = (list[str] if s.kind is CSV else str), None
    elif s.kind is BOOL:
        ann, default = bool, bool(s.default) if not s.required else False
    elif s.kind.repeat:
        ann, default = list[str], []
    else:  # text, parsed by the kind: the default is shown as written, and is not a value (see build_from_cli)
        ann, default = str, (shown or None) if not s.required else ...
    help_text = o.help
    if o.argument:
        param = typer.Argument(help=help_text, show_default=False, metavar=s.name.upper())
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
    for s in specs(cls):
        if s.opt.argument and s.opt.cli and s.name not in kw:
            raise MmdsError(f"give {s.name.upper()} on the command line (or `{s.name}:` in --config): see --help")
    return from_dict(cls, {}, check=False, **kw)
