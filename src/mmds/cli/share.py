"""Sharing commands: ``publish`` and ``pull``."""

from __future__ import annotations

from typing import Annotated

import typer

from mmds.cli.app import app
from mmds.cli.common import ConfigOpt, JsonOpt, console, emit, out
from mmds.cli.progress import LazyBar
from mmds.values import storage_options


@app.command()
def publish(
    root: Annotated[str, typer.Argument(help="Dataset folder (from `mmds collect`).")],
    url: Annotated[str, typer.Argument(help="Destination: a folder, s3://bucket/prefix, hf://datasets/owner/name "
                                       "or another fsspec URL.")],
    no_validate: Annotated[bool, typer.Option("--no-validate", help="Skip `mmds validate` (not recommended).")]
    = False,
    storage_option: Annotated[list[str], typer.Option("--storage-option", help="Backend option key=value "
                                                      "(repeatable), e.g. endpoint_url=http://127.0.0.1:9000.")]
    = [],  # noqa: B006
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Validate a dataset and publish it: content-addressed objects, then a manifest (written last)."""
    from mmds.datasets.publish import publish as run_publish

    with LazyBar(None, "bytes", "publishing", console) as advance:
        s = run_publish(root, url, check=not no_validate, storage_options=storage_options(storage_option),
                        progress=advance)
    if as_json:
        return emit(s)
    out.print(f"[bold green]published[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB) to {s['url']}: uploaded "
              f"{s['uploaded_files']} ({s['uploaded_bytes'] / 2**20:.1f} MiB) in {s['seconds']:.1f} s")
    out.print(f"fingerprint: {s['fingerprint']}")


@app.command()
def pull(
    url: Annotated[str, typer.Argument(help="Where a dataset was published.")],
    root: Annotated[str, typer.Argument(help="New (or empty) folder to download into.")],
    storage_option: Annotated[list[str], typer.Option("--storage-option", help="Backend option key=value.")]
    = [],  # noqa: B006
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Download a published dataset; every file's sha256 is checked before the folder appears."""
    from mmds.datasets.publish import pull as run_pull

    with LazyBar(None, "bytes", "pulling", console) as advance:
        s = run_pull(url, root, storage_options=storage_options(storage_option), progress=advance)
    if as_json:
        return emit(s)
    out.print(f"[bold green]pulled[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB), all verified, in "
              f"{s['seconds']:.1f} s")
    out.print(f"dataset: {s['out']}")
