"""The pretraining methods: what a method module provides, and the registry that lists them.

A method is one module that defines its config dataclass and its ``nn.Module`` class, and
registers the class with :func:`register_method`::

    @register_method("curl", config=CURLConfig, encoders=("conv4", "sagan", "got"),
                     help="CURL baseline: bilinear InfoNCE, momentum key encoder")
    class CURL(MethodBase, nn.Module):
        ...

Everything else is derived from the registry: ``mmds pretrain``'s accepted names and help,
``mmds eval --aux``'s (``aux=True``), the ``--encoder`` check and ``auto`` (``auto_encoder``),
and :func:`mmds.pretrain.build.build_method` (``build``, a hook for what the method builds
differently). mmds' own methods are the modules in :data:`BUILTIN_MODULES`; a method defined
elsewhere registers when its module is imported.

Listing the methods (:func:`names`, :func:`aux_names`, :func:`help_text`) does not import torch:
``mmds --help`` and every other command build their help from it. For mmds' own modules the
decorator's literal ``name``, ``aux`` and ``help`` are read from their source; only a module whose
decorator is not written with literals is imported. :func:`get` and :func:`entries` import them.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, TypeVar, runtime_checkable

from mmds.errors import MmdsError, choose

if TYPE_CHECKING:
    import torch
    from torch import nn

    from mmds.pretrain.build import BuildContext

#: mmds' own method modules (in this package), in the order every listing shows them
BUILTIN_MODULES = ("a2c", "dmr", "ddm", "curl", "ae", "deepmdp", "random_encoder")
#: what a method's loss may ask the loader for (``batch_kind``)
BATCH_KINDS = ("obs", "transition")


class MethodConfig(Protocol):
    """A method's config dataclass: ``--option key=value`` sets its fields; ``--lr`` and
    ``--batch-size`` set these two (``lr`` None: the method picks it in its build hook)."""

    lr: float | None
    batch_size: int


@runtime_checkable
class PretrainMethod(Protocol):
    """What the trainer and ``mmds eval --aux`` use of a method: an ``nn.Module`` (moved to the
    device, checkpointed and broadcast as one) with these members. :class:`MethodBase` supplies
    every one but ``trainable``, ``loss`` and ``export_encoder``."""

    cfg: Any
    """The method's config dataclass instance (None for a method without options)."""
    batch_kind: str
    """The batches ``loss`` wants: ``"obs"`` (``obs``) or ``"transition"`` (``obs``,
    ``next_obs``, ``action``, ``reward``); every batch also has ``index`` (dataset frames)."""
    notes: Sequence[str]
    """Warnings from building the method (e.g. a capped queue): the run's summary repeats them."""

    @property
    def lr(self) -> float | None:
        """Adam's learning rate (the trainer's and ``eval --aux``'s)."""

    @property
    def batch_size(self) -> int:
        """Samples per offline batch (over every ``torchrun`` process together)."""

    @property
    def updates_per_batch(self) -> int:
        """Optimiser steps on each offline batch (A2C: 10)."""

    @property
    def mask_ratio(self) -> float:
        """The loader's masking of one random stream per frame, offline (DDM: 0.2; 0: none)."""

    def trainable(self) -> list[nn.Parameter]:
        """The parameters the method's optimiser trains ([]: nothing to train, no steps run)."""

    def loss(self, batch: dict[str, Any], generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of one batch and its logged scalars (``{"loss": ..., term: ...}``); ``generator``
        draws the method's own augmentations (checkpointed: resumed runs draw the same)."""

    def after_step(self) -> None:
        """After each optimiser step (moving-average targets)."""

    def after_batch(self) -> None:
        """After a batch's updates (A2C: its keys into the queue)."""

    def gather_batch(self, gather: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """Under ``torchrun``, before ``after_batch``: ``gather`` concatenates a tensor of every
        process (A2C: every process's keys go into every queue)."""

    def export_encoder(self) -> nn.Module:
        """The encoder that ``mmds pretrain`` exports and ``eval --aux`` gives the agent."""


class MethodBase:
    """Defaults of :class:`PretrainMethod`'s optional members, mixed into a method's module:
    ``class M(MethodBase, nn.Module)``. ``lr`` and ``batch_size`` come from ``cfg``."""

    cfg: Any = None
    batch_kind: str = "obs"
    notes: Sequence[str] = ()
    updates_per_batch: int = 1
    mask_ratio: float = 0.0

    @property
    def lr(self) -> float | None:
        """The config's ``lr``."""
        return self.cfg.lr

    @property
    def batch_size(self) -> int:
        """The config's ``batch_size``."""
        return self.cfg.batch_size

    def after_step(self) -> None:
        """Nothing to do after a step."""

    def after_batch(self) -> None:
        """Nothing to do after a batch."""

    def gather_batch(self, gather: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """No state shared across processes."""


BuildHook = Callable[["BuildContext"], PretrainMethod]


@dataclass(frozen=True)
class MethodEntry:
    """One registered method."""

    name: str
    cls: type
    config: type | None  # its config dataclass (None: no options)
    encoders: tuple[str, ...]  # the --encoder names it builds on
    auto_encoder: str  # --encoder auto: the paper's
    aux: bool  # whether it trains jointly with SAC (mmds eval --aux)
    help: str  # one line for the CLI
    build: BuildHook | None  # None: cls(encoder, config, streams=, image_size=, action_dim=, build=)
    module: str  # where it was registered

    def create(self, ctx: BuildContext) -> PretrainMethod:
        """The method's module from a build context (its hook, else the common constructor)."""
        if self.build is not None:
            return self.build(ctx)
        return self.cls(ctx.encoder(), ctx.config, streams=ctx.streams, image_size=ctx.image_size,
                        action_dim=ctx.action_dim, build=ctx.sub_encoder)


class Listing(NamedTuple):
    """What the CLI lists of a method (read without importing mmds' own modules)."""

    name: str
    aux: bool
    help: str


_ENTRIES: dict[str, MethodEntry] = {}
T = TypeVar("T", bound=type)


def register_method(name: str, *, config: type | None, encoders: Sequence[str], auto_encoder: str = "conv4",
                    aux: bool = False, help: str, build: BuildHook | None = None) -> Callable[[T], T]:
    """Class decorator: register a :class:`PretrainMethod` under ``name``. ``encoders``: the
    ``--encoder`` names it accepts; ``auto_encoder``: the one ``--encoder auto`` picks; ``aux``:
    it runs as ``eval --aux``; ``help``: one line for the CLI; ``build``: a hook taking a
    :class:`~mmds.pretrain.build.BuildContext` for what it builds unlike the common constructor."""
    encoders = tuple(encoders)
    if not name.isidentifier() or name != name.lower():
        raise MmdsError(f"method name {name!r}: use a lower-case identifier")
    if auto_encoder not in encoders:
        raise MmdsError(f"method {name}: auto_encoder {auto_encoder!r} is not among its encoders {encoders}")
    if not help or "\n" in help:
        raise MmdsError(f"method {name}: help must be one line")
    if config is not None and not dataclasses.is_dataclass(config):
        raise MmdsError(f"method {name}: config must be a dataclass (or None)")

    def register(cls: T) -> T:
        owner = _ENTRIES[name].module if name in _ENTRIES else _builtin_owner(name)
        if owner is not None and (name in _ENTRIES or owner != cls.__module__):
            raise MmdsError(f"method {name!r} is already registered (by {owner}): choose another name")
        _ENTRIES[name] = MethodEntry(name, cls, config, encoders, auto_encoder, bool(aux), help, build,
                                     cls.__module__)
        return cls

    return register


def unregister(name: str) -> None:
    """Remove a registered method (tests; a method of mmds' own comes back only with a new process)."""
    del _ENTRIES[name]


def get(name: str) -> MethodEntry:
    """The registered method ``name`` (mmds' own are imported first); unknown: a one-line error."""
    if name not in _ENTRIES:
        _import_builtins()
    if name not in _ENTRIES:
        raise choose("method", name, names())
    return _ENTRIES[name]


def entries() -> list[MethodEntry]:
    """Every registered method: mmds' own in :data:`BUILTIN_MODULES` order, then the others."""
    _import_builtins()
    order = {n: i for i, n in enumerate(names())}
    return sorted(_ENTRIES.values(), key=lambda e: order[e.name])


def listings() -> list[Listing]:
    """Name, aux and help of every method, in listing order, without importing mmds' own."""
    out: list[Listing] = []
    for module in BUILTIN_MODULES:
        found = declared(module)
        if found is None:  # not written with literals: ask the module itself
            importlib.import_module(f"{__package__}.{module}")
            found = [_listing(e) for e in _ENTRIES.values() if e.module == f"{__package__}.{module}"]
        out += found
    builtin = {f"{__package__}.{m}" for m in BUILTIN_MODULES}
    return out + [_listing(e) for e in _ENTRIES.values() if e.module not in builtin]


def names() -> tuple[str, ...]:
    """Every method ``mmds pretrain`` accepts (a2c, dmr, ddm, curl, ae, deepmdp, random, then any other)."""
    return tuple(x.name for x in listings())


def aux_names() -> tuple[str, ...]:
    """The methods ``mmds eval --aux`` accepts, in the same order."""
    return tuple(x.name for x in listings() if x.aux)


def help_text() -> str:
    """``mmds pretrain``'s help for its METHOD argument: every method with its line."""
    return "Method: " + "; ".join(f"{x.name} ({x.help})" for x in listings()) + "."


def _listing(e: MethodEntry) -> Listing:
    return Listing(e.name, e.aux, e.help)


def _import_builtins() -> None:
    for module in BUILTIN_MODULES:  # by name: the method modules import this one
        importlib.import_module(f"{__package__}.{module}")


def _builtin_owner(name: str) -> str | None:
    """The module of mmds' own that declares ``name`` (None: none)."""
    for module in BUILTIN_MODULES:
        if any(x.name == name for x in declared(module) or ()):
            return f"{__package__}.{module}"
    return None


_DECLARED: dict[str, list[Listing] | None] = {}


def declared(module: str) -> list[Listing] | None:
    """The ``@register_method(...)`` calls of one of mmds' own modules, read from its source
    (cached); None where one is not written with literal ``name``, ``aux`` and ``help``."""
    if module not in _DECLARED:
        text = (Path(__file__).parent / f"{module}.py").read_text(encoding="utf-8")
        found: list[Listing] | None = []
        for start in _decorator_starts(text):
            item = _literal_call(text, start)
            if item is None:
                found = None
                break
            found.append(item)
        _DECLARED[module] = found
    return _DECLARED[module]


def _decorator_starts(text: str) -> list[int]:
    """Offsets just after the ``@`` of each ``@register_method(`` at a line's start."""
    marker = "\n@register_method("
    out, i = [], text.find(marker)
    while i >= 0:
        out.append(i + 2)
        i = text.find(marker, i + 1)
    return out


def _literal_call(text: str, start: int) -> Listing | None:
    """Parse the decorator call that starts at ``start`` (it ends where the class line begins)."""
    end = min((j for j in (text.find(f"\n{w}", start) for w in ("class ", "def ", "@")) if j >= 0), default=len(text))
    try:
        call = ast.parse(text[start:end], mode="eval").body
        kw: Mapping[str, Any] = {k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg in ("aux", "help")}
        return Listing(ast.literal_eval(call.args[0]), bool(kw.get("aux", False)), kw["help"])
    except (SyntaxError, ValueError, AttributeError, IndexError, KeyError):  # not a literal declaration
        return None
