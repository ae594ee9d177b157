"""Messages about stores that name the problem and never a secret: URLs without credentials,
the values to scrub (credential variables, secret-looking storage options, URL user info and query
strings), and errors of the local download folder told apart from the store's. Shared by
:mod:`mmds.datasets.publish` and :mod:`mmds.datasets.hub`."""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import quote

from mmds.errors import MmdsRuntimeError, disk_full

_ENV_SECRETS = ("AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "HF_TOKEN", "AWS_ACCESS_KEY_ID")
_SECRET_NAME = re.compile(r"key|secret|token|pass|cred|auth|sig|session|account", re.I)
_USERINFO = re.compile(r"://([^/?#@\s]+)@")
_QUERY_VALUE = re.compile(r"[?&][^=&#\s]+=([^&#\s\"']+)")


def safe_url(url: str) -> str:
    """A URL without credentials (user:password@ or a query string) for messages."""
    if "://" in url:
        scheme, rest = url.split("://", 1)
        rest = rest.split("@", 1)[-1] if "@" in rest.split("/", 1)[0] else rest
        return f"{scheme}://{rest.split('?', 1)[0]}"
    return url


def secrets_of(url: str, storage_options: dict | None, extra: tuple[str, ...] = ()) -> list[str]:
    """Every value a message must not show: credential variables, secret-looking storage options
    (by name, nested dicts included), and user info / query values of any URL among them."""
    found = {os.environ[v] for v in _ENV_SECRETS if os.environ.get(v)} | set(extra)

    def visit(name: str, value: object) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                visit(str(k), v)
        elif isinstance(value, list | tuple):
            for v in value:
                visit(name, v)
        elif isinstance(value, str | int | float) and not isinstance(value, bool):
            text = str(value)
            if _SECRET_NAME.search(name):
                found.add(text)
            for info in _USERINFO.findall(text):
                found.update((info, info.split(":", 1)[-1]))
            if "://" in text:
                found.update(_QUERY_VALUE.findall(text))

    visit("", storage_options or {})
    visit("url", url)
    return sorted((s for s in found if len(s) >= 3), key=len, reverse=True)


def scrub(text: str, secrets: list[str]) -> str:
    """``text`` without ``secrets`` (as given or URL-quoted), nor any URL's user info or query string."""
    for s in secrets:
        text = text.replace(s, "***").replace(quote(s, safe=""), "***")
    text = re.sub(r"://[^/\s@\"'`]+@", "://***@", text)
    return re.sub(r"(://[^\s\"'`?]*)\?[^\s\"'`]*", r"\1?***", text)


def first_line(exc: BaseException, secrets: list[str]) -> str:
    text = scrub(str(exc), secrets)
    return text.splitlines()[0][:300] if text.strip() else ""


def local_error(exc: BaseException, part: Path, dst: Path) -> MmdsRuntimeError | None:
    """An error writing the download folder (not the store's): a full disk, a permission, ..."""
    full = disk_full(exc, dst, f"pull again (it resumes from the verified files in {part.name})")
    if full is not None:
        return full
    mine = [os.path.abspath(part), os.path.abspath(dst)]
    seen = 0
    while exc is not None and seen < 10:
        name = getattr(exc, "filename", None) if isinstance(exc, OSError) else None
        if isinstance(name, str | bytes):
            f = os.path.abspath(os.fsdecode(name))
            if any(f == m or f.startswith(m + os.sep) or m.startswith(f + os.sep) for m in mine):
                if isinstance(exc, PermissionError):
                    return MmdsRuntimeError(f"cannot write to {f}: permission denied: choose a folder you can write "
                                            "to (or fix its permissions)")
                return MmdsRuntimeError(f"cannot write to {f}: {exc.strerror or type(exc).__name__}: fix that, "
                                        f"then pull again (it resumes from the verified files in {part.name})")
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None
