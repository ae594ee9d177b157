"""Typer app. Every command parses options, calls one library function and prints results.

User mistakes (:class:`mmds.MmdsError`) print one ``error:`` line and exit with status 2.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from mmds import __version__
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError

app = typer.Typer(
    name="mmds",
    no_args_is_help=True,
    add_completion=False,
    help="Multi-modal datasets and representation pretraining for visual RL.",
)
console = Console(stderr=True)
out = Console()


def _csv(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


def _version(value: bool) -> None:
    if value:
        out.print(f"mmds {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Multi-modal datasets and representation pretraining for visual RL."""


@app.command()
def demo(
    out_dir: Annotated[
        str, typer.Option("--out", help="Output folder (an earlier demo there is replaced).")
    ] = "runs/demo",
    env: Annotated[str, typer.Option(help="Task id, dmc:<domain>-<task>.")] = "dmc:cartpole-swingup",
    modalities: Annotated[
        str, typer.Option(help="Comma-separated: rgb,depth,segmentation,events,state.")
    ] = "rgb,depth,segmentation,events,state",
    cameras: Annotated[str, typer.Option(help="Comma-separated camera names or ids.")] = "fixed",
    size: Annotated[int, typer.Option(help="Image side in pixels.")] = 84,
    episodes: Annotated[int, typer.Option(help="Episodes to record.")] = 2,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Recorded frames per episode.")] = 50,
    condition: Annotated[str, typer.Option(help="normal, midnight, dazzling, noisy, occlusion (or a+b).")] = "normal",
    seed: Annotated[int, typer.Option(help="Seed of the task, sensors and policy.")] = 0,
    profile: Annotated[str, typer.Option(help="Visual profile: fast or standard.")] = "fast",
    events: Annotated[str, typer.Option(help="Event-simulator preset.")] = "carla-default",
) -> None:
    """Record a short multi-modal episode set (random policy) and show where it went."""
    from mmds.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        out=out_dir,
        env=env,
        modalities=_csv(modalities),
        cameras=_csv(cameras),
        size=size,
        episodes=episodes,
        max_steps=max_steps,
        condition=condition,
        seed=seed,
        profile=profile,
        events=events,
    )
    with LazyBar(episodes * max_steps, "frames", "recording", console) as advance:
        summary = run_demo(cfg, progress=advance)
    mb = summary["bytes"] / 2**20
    out.print(
        f"[bold green]recorded[/] {summary['episodes']} episodes, {summary['frames']} frames, "
        f"{mb:.1f} MiB in {summary['seconds']:.1f} s"
    )
    out.print(f"dataset:       {summary['out']}")
    out.print(f"contact sheet: {summary['contact_sheet']}")


@app.command()
def envs() -> None:
    """List the tasks, conditions, event presets and visual profiles."""
    from mmds.envs import CONDITIONS, dmc_tasks
    from mmds.envs.renderer import PROFILES
    from mmds.sensors import EVENT_PRESETS

    table = Table(title="mmds tasks")
    table.add_column("task")
    table.add_column("action repeat", justify="right")
    from mmds.envs.registry import default_action_repeat, parse_env_id

    for t in dmc_tasks():
        table.add_row(t, str(default_action_repeat(parse_env_id(t)[0])))
    out.print(table)
    out.print("conditions:    " + ", ".join(CONDITIONS) + "  (combine with '+')")
    out.print("event presets: " + ", ".join(EVENT_PRESETS))
    out.print("profiles:      " + ", ".join(PROFILES))


def main() -> None:
    """Console-script entry point: user errors become one line and exit status 2."""
    try:
        app()
    except MmdsError as exc:
        console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
