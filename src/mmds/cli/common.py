"""What every command shares: consoles, value parsers, ``--config FILE``, ``--json`` and the
entry point that turns errors into one ``error:`` line and an exit status.

Exit status: 0 success; 2 a usage mistake (:class:`mmds.MmdsError`: bad option, unknown task,
occupied output); 1 a runtime failure (:class:`mmds.errors.MmdsRuntimeError`, a full disk, a
permission error, an unexpected exception); 130 interrupted. ``--debug`` anywhere on the command
line (or ``MMDS_DEBUG=1``) also prints the traceback.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from mmds.errors import MmdsError, MmdsRuntimeError, disk_full
from mmds.userfiles import read_config_file

console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


# ---- --config FILE ------------------------------------------------------------------------------
def _load_config(ctx: typer.Context, param, value: str) -> str:
    """Eager ``--config`` callback: the file's values become the command's defaults (so any option
    given on the command line wins). Keys are the option names (``max-steps`` or ``max_steps``)."""
    if not value or ctx.resilient_parsing:
        return value
    by_key = {}
    for p in ctx.command.params:
        if p.name in ("config", "as_json"):
            continue
        by_key[p.name] = p
        for o in getattr(p, "opts", ()):
            by_key[o.lstrip("-").replace("-", "_")] = p
    defaults = {}
    for key, v in read_config_file(value).items():
        p = by_key.get(str(key).replace("-", "_"))
        if p is None:
            raise MmdsError(f"--config {value}: unknown option {key!r} for `mmds {ctx.info_name}` "
                            f"(see `mmds {ctx.info_name} --help`)")
        many = getattr(p, "multiple", False) or p.nargs == -1
        if isinstance(v, bool) != bool(getattr(p, "is_flag", False)) and not isinstance(v, list | dict):
            want = "true or false" if getattr(p, "is_flag", False) else "a value, not true / false"
            raise MmdsError(f"--config {value}: {key}: expected {want}, got {v!r}")
        if isinstance(v, list) and not many:
            v = ",".join(map(str, v))  # comma-separated options
        elif isinstance(v, dict) and many:
            v = [f"{k}={json.dumps(x) if not isinstance(x, str) else x}" for k, x in v.items()]  # key=value options
        elif many and not isinstance(v, list):
            v = [v]
        try:
            p.process_value(ctx, v)  # the option's own type check, reported against the file
        except Exception as exc:  # noqa: BLE001 - click's BadParameter (typer vendors its own click)
            raise MmdsError(f"--config {value}: {key}: {getattr(exc, 'message', None) or exc}") from None
        defaults[p.name] = v
    ctx.default_map = {**(ctx.default_map or {}), **defaults}
    return value


ConfigOpt = Annotated[str, typer.Option("--config", is_eager=True, callback=_load_config,
                                        help="YAML or TOML file with any of these options (names as here); options "
                                        "given on the command line win.")]
#: ``--config FILE`` of a command built with :func:`mmds.cli.options.command`: the file is read into the
#: command's config (options given on the command line win), with the config's own checks
ConfigFileOpt = Annotated[str, typer.Option("--config", help="YAML or TOML file with any of these options (names "
                                            "as here, - or _); options given on the command line win.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout (for scripts).")]


def emit(result: dict) -> None:
    """The command's result as one JSON document on stdout."""
    sys.stdout.write(json.dumps(result, indent=2, default=str) + "\n")
    sys.stdout.flush()


def warn(warnings: list[str]) -> None:
    for w in warnings:
        console.print(f"[bold yellow]warning:[/] {escape(w)}")


def note(notes: list[str]) -> None:
    for n in notes:
        console.print(f"[bold]note:[/] {escape(n)}")


def spread_text(fs: dict) -> str:
    """The pretraining summary's feature-spread figures in one line (red when collapsed)."""
    colour = "red" if fs["collapsed"] or fs["offset_dominated"] else "green"
    return (f"feature spread [bold {colour}]{fs['relative']:.3g}x[/] the fresh encoder's, direction "
            f"{fs['relative_direction']:.3g}x, on {fs['frames']} frames of {fs['on']} (collapse below 0.1x)"
            + (", COLLAPSED" if fs["collapsed"] else ""))


# ---- entry point --------------------------------------------------------------------------------
def _error(message: str, code: int, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    sys.exit(code)


def _output_folder() -> str:
    """The command line's ``--out`` value (where a full disk most likely struck), else a generic name."""
    argv = sys.argv[1:]
    for i, a in enumerate(argv):
        if a == "--out" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return "the output folder"


def _os_error(exc: OSError) -> MmdsRuntimeError:
    """An OSError that escaped a command, as one line: a full disk, a permission, a missing file."""
    full = disk_full(exc, exc.filename or _output_folder(), "run again (with --resume where the command has it)")
    if full is not None:
        return full
    where = exc.filename or "a file"
    if isinstance(exc, PermissionError):
        return MmdsRuntimeError(f"cannot access {where}: permission denied: choose a folder you can write to "
                                "(or fix its permissions)")
    return MmdsRuntimeError(f"{exc.strerror or type(exc).__name__}: {where}")


def main(app: typer.Typer) -> None:
    """Run ``app``; errors become one ``error:`` line and the exit status above."""
    debug = "--debug" in sys.argv[1:] or os.environ.get("MMDS_DEBUG") not in (None, "", "0")
    sys.argv = [a for a in sys.argv if a != "--debug"]
    try:
        app()
    except MmdsError as exc:
        _error(str(exc), exc.exit_code, debug)
    except KeyboardInterrupt:
        _error("interrupted (run again with --resume where the command has it)", 130, debug)
    except OSError as exc:
        _error(str(_os_error(exc)), 1, debug)
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback with --debug
        full = disk_full(exc, _output_folder(), "run again (with --resume where the command has it)")
        if full is not None:
            _error(str(full), 1, debug)
        text = str(exc).splitlines()[0] if str(exc) else ""
        _error(f"unexpected {type(exc).__name__}: {text} (run again with --debug for the traceback, and please "
               "report it)", 1, debug)
