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
console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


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
    episodes: Annotated[int, typer.Option(help="Episodes to record (the last is held out of pretraining).")] = 4,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Recorded frames per episode.")] = 50,
    condition: Annotated[str, typer.Option(help="normal, midnight, dazzling, noisy, occlusion (or a+b).")] = "normal",
    seed: Annotated[int, typer.Option(help="Seed of the task, sensors and policy.")] = 0,
    profile: Annotated[str, typer.Option(help="Visual profile: fast or standard.")] = "fast",
    events: Annotated[str, typer.Option(help="Event-simulator preset.")] = "carla-default",
    pretrain_steps: Annotated[int, typer.Option("--pretrain-steps", help="a2c pretraining steps.")] = 200,
    encoder: Annotated[str, typer.Option(help="a2c's encoder: auto (sagan, A2C Table 2; needs --size 64 or more) "
                                         "or conv4.")] = "auto",
    eval_frames: Annotated[str, typer.Option("--eval-frames", help="SAC frames per seed and encoder.")] = "2000",
    seeds: Annotated[int, typer.Option(help="Evaluation seeds.")] = 2,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Episodes per evaluation.")] = 2,
    record_only: Annotated[bool, typer.Option("--record-only", help="Only collect and view (no training).")]
    = False,
) -> None:
    """The pipeline on small budgets: collect, view, pretrain a2c, eval it frozen vs scratch, report."""
    from mmds.datasets.collect import CollectConfig
    from mmds.demo import PipelineBudget, run_demo

    if min(pretrain_steps, seeds, eval_episodes, _frames(eval_frames)) < 1:
        raise MmdsError("--pretrain-steps, --eval-frames, --eval-episodes and --seeds must be at least 1")
    budget = PipelineBudget(train=not record_only, pretrain_steps=pretrain_steps, eval_frames=_frames(eval_frames),
                            seeds=seeds, eval_episodes=eval_episodes, encoder=encoder)

    cfg = CollectConfig(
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
    def bars(label: str, total: int, unit: str):
        return LazyBar(total, unit, label, console, rate=True)

    summary = run_demo(cfg, budget=budget, bars=bars)
    mb = summary["bytes"] / 2**20
    out.print(f"[bold green]recorded[/] {summary['episodes']} episodes, {summary['frames']} frames, "
              f"{mb:.1f} MiB in {summary['seconds']:.1f} s (LeRobot v3 + ROS 2 MCAP)")
    if "report_rows" in summary:
        for row in summary["report_rows"]:
            out.print(f"  {row['run']:24} {row['condition']:9} final return {row['mean']:7.1f} ± {row['std']:.1f} "
                      f"(IQM {row['iqm']:.1f}, {row['seeds']} seeds)")
    out.print(f"dataset:       {summary['dataset']}")
    out.print(f"contact sheet: {summary['contact_sheet']}")
    out.print(f"video:         {summary['video']}")
    if "encoder" in summary:
        out.print(f"encoder:       {summary['encoder']} ({_spread_text(summary['feature_spread'])})")
        _warn(summary["pretrain_warnings"])
        out.print(f"report:        {summary['report']}")
        out.print(f"curves:        {summary['report_figure']}")
    out.print(f"next:          mmds info {summary['dataset']}")


@app.command()
def collect(
    ctx: typer.Context,
    env: Annotated[str, typer.Option(help="Task id, dmc:<domain>-<task> (see `mmds envs`).")] = "dmc:cartpole-swingup",
    modalities: Annotated[str, typer.Option(help="Comma-separated: rgb,depth,segmentation,events,state.")]
    = "rgb,depth,state",
    cameras: Annotated[str, typer.Option(help="Comma-separated camera names or ids (default: the task's usual one).")]
    = "",
    size: Annotated[int, typer.Option(help="Image side in pixels.")] = 84,
    episodes: Annotated[int, typer.Option(help="Episodes to record (the total, when resuming).")] = 10,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Recorded frames per episode.")] = 100,
    policy: Annotated[str, typer.Option(help="random, ou (Ornstein-Uhlenbeck) or a policy checkpoint folder.")]
    = "random",
    noise: Annotated[float, typer.Option(help="Gaussian action noise, std as a fraction of the action half-range.")]
    = 0.0,
    condition: Annotated[str, typer.Option(help="normal, midnight, dazzling, noisy, occlusion (or a+b).")] = "normal",
    seed: Annotated[int, typer.Option(help="Base seed: episode i uses seed + i.")] = 0,
    format: Annotated[str, typer.Option("--format", help="lerobot, mcap or lerobot,mcap.")] = "lerobot",
    workers: Annotated[int, typer.Option(help="Worker processes (one renderer each).")] = 1,
    out_dir: Annotated[str, typer.Option("--out", help="Output dataset folder (new, or with --resume).")]
    = "data/cartpole",
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted collection in --out.")] = False,
    profile: Annotated[str, typer.Option(help="Visual profile: fast or standard.")] = "fast",
    events: Annotated[str, typer.Option(help="Event-simulator preset (see `mmds envs`).")] = "carla-default",
    event_tensor: Annotated[bool, typer.Option("--event-tensor", help="Also store the event voxel grids "
                                               "(raw events always go to the sidecar).")] = False,
    codec: Annotated[str, typer.Option(help="RGB video codec: h264 (fast on CPU), libsvtav1 or hevc.")] = "h264",
    rgb_storage: Annotated[str, typer.Option("--rgb-storage", help="video, or image (lossless PNG).")] = "video",
    writer: Annotated[str, typer.Option(help="LeRobot writer: fast (same files, ~2x less CPU) or lerobot "
                                        "(LeRobotDataset.add_frame/save_episode).")] = "fast",
    config: Annotated[str, typer.Option("--config", help="YAML or TOML file with any of these options; "
                                        "options given on the command line win.")] = "",
) -> None:
    """Record multi-modal episodes to a LeRobot v3 dataset and/or ROS 2 MCAP files (crash-safe, parallel)."""
    from mmds.datasets.collect import CollectConfig, load_config_file
    from mmds.datasets.collect import collect as run_collect

    values = {"env": env, "modalities": _csv(modalities), "cameras": _csv(cameras) or None, "size": size,
              "episodes": episodes, "max_steps": max_steps, "policy": policy, "noise": noise,
              "condition": condition, "seed": seed, "format": _csv(format), "workers": workers, "out": out_dir,
              "resume": resume, "profile": profile, "events": events, "event_tensor": event_tensor,
              "codec": codec, "rgb_storage": rgb_storage, "writer": writer}
    if config:
        param_of = {"out": "out_dir"}
        for key, value in load_config_file(config).items():
            source = ctx.get_parameter_source(param_of.get(key, key))
            if source is None or source.name == "DEFAULT":
                values[key] = tuple(_csv(value)) if key in ("modalities", "cameras", "format") and \
                    isinstance(value, str) else (tuple(value) if isinstance(value, list) else value)
    cfg = CollectConfig(**values)
    with LazyBar(cfg.episodes * cfg.max_steps, "frames", "collecting", console, rate=True) as advance:
        summary = run_collect(cfg, progress=advance)
    out.print(f"[bold green]collected[/] {summary['new_episodes']} new episodes ({summary['episodes']} in all), "
              f"{summary['frames']} frames, {summary['bytes'] / 2**20:.1f} MiB, {summary['seconds']:.1f} s "
              f"-> {', '.join(summary['formats'])}")
    out.print(f"dataset: {summary['out']}")


@app.command()
def info(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the full description as JSON.")] = False,
) -> None:
    """Streams, episodes, frames, size on disk, condition and spec of a dataset."""
    import json

    from mmds.datasets.info import dataset_info

    d = dataset_info(root)
    if as_json:
        out.print_json(json.dumps(d, default=str))
        return
    out.print(f"[bold]{d['root']}[/]  {d['env']} · condition {d['condition']} · profile {d['profile']} · "
              f"{d['fps']:g} fps (LeRobot {d['lerobot_fps']}) · {', '.join(d['formats'])}")
    out.print(f"{d['episodes']} episodes, {d['frames']} frames, {d['events']} events, "
              f"{d['bytes'] / 2**20:.1f} MiB (" + ", ".join(f"{k} {v / 2**20:.1f}" for k, v in
                                                      d["bytes_by_part"].items()) + ")")
    table = Table(title="streams")
    for col in ("key", "modality", "shape", "dtype", "unit"):
        table.add_column(col)
    for st in d["streams"]:
        table.add_row(st["key"], st["modality"], "x".join(map(str, st["shape"])), st["dtype"], st["unit"])
    out.print(table)
    for cam in d["cameras"]:
        K = cam.get("K")
        fov = f", fovy {cam['fovy_deg']:g} deg" if "fovy_deg" in cam else ""
        intr = f", fx={K[0][0]:.2f}, fy={K[1][1]:.2f}, cx={K[0][2]:.1f}, cy={K[1][2]:.1f}" if K else \
            " (no camera info)"
        out.print(f"camera {cam['name']}: {cam['width']}x{cam['height']}{fov}{intr}")
    if d["unmerged_episodes"]:
        out.print(f"[yellow]{len(d['unmerged_episodes'])} finished episodes are not merged yet: "
                  "run `mmds collect --resume`[/]")


@app.command()
def validate(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    repair: Annotated[bool, typer.Option("--repair", help="Finish or discard interrupted work and truncate to "
                                         "the longest valid prefix of episodes.")] = False,
) -> None:
    """Check a dataset against its meta/mmds.json (exit 1 when anything is wrong)."""
    from mmds.datasets import validate as V

    if repair:
        result = V.repair(root)
        out.print(f"repaired: merged {len(result['merged'])} staged episodes, kept {result['kept_episodes']} "
                  f"episodes, removed {len(result['removed'])} leftovers")
        report = result["report"]
    else:
        report = V.validate(root).to_dict()
    for w in report["warnings"]:
        out.print(f"[yellow]warning:[/] {w}")
    for e in report["errors"]:
        out.print(f"[red]error:[/] {e}")
    if report["ok"]:
        out.print(f"[bold green]valid[/]: {report['episodes']} episodes, {report['frames']} frames")
    else:
        bad = report["first_bad_episode"]
        out.print(f"[bold red]invalid[/]: {len(report['errors'])} problems"
                  + (f"; episodes from {bad} on are affected" if bad is not None else "")
                  + ("" if repair else " (`mmds validate --repair` truncates to the valid prefix)"))
        raise typer.Exit(1)


@app.command()
def view(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    episode: Annotated[int, typer.Option(help="Episode index.")] = 0,
    out_dir: Annotated[str, typer.Option("--out", help="Where to write the PNG and MP4 (default DIR/views).")] = "",
) -> None:
    """A contact sheet (PNG) and a video (MP4) of every modality of one episode."""
    from mmds.datasets.view import view as run_view

    r = run_view(root, episode, out_dir or None)
    out.print(f"contact sheet: {r['contact_sheet']}")
    out.print(f"video:         {r['video']}  ({r['frames']} frames: {', '.join(r['streams'])})")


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


def _options(pairs: list[str]) -> dict:
    """``key=value`` method options; values parsed as JSON where they can be (numbers, booleans, lists)."""
    import json

    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise MmdsError(f"--option {pair!r}: expected key=value (e.g. --option queue_size=4096)")
        key, value = pair.split("=", 1)
        try:
            out[key.strip().replace("-", "_")] = json.loads(value)
        except ValueError:
            out[key.strip().replace("-", "_")] = value
    return out


@app.command()
def pretrain(
    method: Annotated[str, typer.Argument(help="Method: a2c, dmr, ddm; baselines curl, ae, deepmdp, random "
                                          "(untrained).")],
    data: Annotated[str, typer.Option(help="A LeRobot v3 dataset folder (from `mmds collect`).")] = "",
    encoder: Annotated[str, typer.Option(help="Encoder architecture: auto (the method's paper encoder: a2c sagan, "
                                         "ddm its dissected ddm trunks, others conv4), sagan (A2C Table 2, "
                                         "512-d), conv4 (DrQ, 50-d per stream); ddm: its trunk (ddm, conv4, "
                                         "sagan).")] = "auto",
    steps: Annotated[int, typer.Option(help="Gradient steps.")] = 1000,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Batch size (0: the method's default, a2c 256).")]
    = 0,
    lr: Annotated[float, typer.Option(help="Learning rate (0: the method's default, a2c 0.01 with sagan).")] = 0.0,
    frame_stack: Annotated[int, typer.Option("--frame-stack", help="Frames stacked per observation.")] = 3,
    streams: Annotated[str, typer.Option(help="Comma-separated image features (default: all of the dataset's).")]
    = "",
    out_dir: Annotated[str, typer.Option("--out", help="Output folder (new, or with --resume).")] = "runs/pretrain",
    resume: Annotated[bool, typer.Option("--resume", help="Continue from DIR/checkpoint.pt, exactly.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, sampling and augmentation.")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")] = "auto",
    no_attention: Annotated[bool, typer.Option("--no-attention", help="A2C without its attention layers "
                                               "(the paper's ablation).")] = False,
    checkpoint_every: Annotated[int, typer.Option("--checkpoint-every", help="Steps between checkpoints.")] = 100,
    precision: Annotated[str, typer.Option(help="auto (bf16 autocast on CUDA, fp32 on CPU), bf16 or fp32.")]
    = "auto",
    compile_: Annotated[bool, typer.Option("--compile", help="torch.compile the method's loss.")] = False,
    compile_backend: Annotated[str, typer.Option("--compile-backend", help="torch.compile backend (inductor; "
                                                 "aot_eager needs no C compiler).")] = "inductor",
    tensorboard: Annotated[bool, typer.Option(help="Also log metrics to DIR/tensorboard.")] = True,
    holdout: Annotated[float, typer.Option(help="Fraction of episodes held out of training for the feature-spread "
                                           "check (0: train on all).")] = 0.1,
    option: Annotated[list[str], typer.Option("--option", help="Method option key=value (repeatable), e.g. "
                                              "queue_size=4096, momentum=0.999, temperature=0.07.")] = [],  # noqa: B006
) -> None:
    """Pretrain a visual encoder offline on a recorded dataset; exports DIR/encoder."""
    from mmds.pretrain import PretrainConfig
    from mmds.pretrain import pretrain as run_pretrain

    cfg = PretrainConfig(method=method, data=data, encoder=encoder, steps=steps, batch_size=batch_size or None,
                         lr=lr or None, frame_stack=frame_stack, streams=_csv(streams) or None, out=out_dir,
                         resume=resume, seed=seed, device=device, no_attention=no_attention,
                         checkpoint_every=checkpoint_every, precision=precision, compile=compile_,
                         compile_backend=compile_backend, tensorboard=tensorboard, holdout=holdout,
                         options=_options(option))
    with LazyBar(steps, "steps", f"pretraining {method}", console, rate=True) as advance:
        summary = run_pretrain(cfg, progress=advance)
    if "rank" in summary:  # a non-zero torchrun rank: rank 0 reports
        return
    final = summary.get("final") or {}
    shown = ", ".join(f"{k} {v:.4g}" for k, v in final.items() if k not in ("step", "time"))
    out.print(f"[bold green]pretrained[/] {method}/{summary['encoder']}: {summary['steps']} steps in "
              f"{summary['seconds']:.1f} s" + (f" ({shown})" if shown else "")
              + f", data wait {100 * summary['data_wait_fraction']:.1f}%"
              + (f", {summary['world_size']} processes" if summary["world_size"] > 1 else ""))
    out.print(_spread_text(summary["feature_spread"]))
    _warn(summary["warnings"])
    out.print(f"encoder: {summary['encoder_path']}")


def _spread_text(fs: dict) -> str:
    """The pretraining summary's feature-spread figures in one line (red when collapsed)."""
    colour = "red" if fs["collapsed"] or fs["offset_dominated"] else "green"
    return (f"feature spread [bold {colour}]{fs['relative']:.3g}x[/] the fresh encoder's, direction "
            f"{fs['relative_direction']:.3g}x, on {fs['frames']} frames of {fs['on']} (collapse below 0.1x)"
            + (", COLLAPSED" if fs["collapsed"] else ""))


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        console.print(f"[bold yellow]warning:[/] {w}")


@app.command()
def probe(
    encoder: Annotated[str, typer.Argument(help="An exported encoder folder (e.g. runs/a2c/encoder).")],
    data: Annotated[str, typer.Option(help="Dataset to probe on (its last episodes are held out).")] = "",
    holdout: Annotated[float, typer.Option(help="Fraction of episodes held out.")] = 0.3,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    out_file: Annotated[str, typer.Option("--out", help="Also write the report as JSON here.")] = "",
) -> None:
    """Linear probe from frozen features to the physics state: R^2 per state dimension on held-out episodes."""
    from mmds.pretrain.probe import probe as run_probe

    if not data:
        raise MmdsError("--data is required: the dataset to probe on")
    r = run_probe(encoder, data, holdout=holdout, device=device, out=out_file or None)
    table = Table(title=f"linear probe of {r['method']} ({r['train_episodes']} train / {r['test_episodes']} "
                  "held-out episodes)")
    table.add_column("physics dim")
    table.add_column("R^2", justify="right")
    for k, v in r["r2"].items():
        table.add_row(k, f"{v:.3f}")
    table.add_row("[bold]mean[/]", f"[bold]{r['r2_mean']:.3f}[/]")
    out.print(table)


@app.command()
def cache(root: Annotated[str, typer.Argument(help="Dataset folder.")]) -> None:
    """Build (or check) the decoded training cache of a dataset (DIR/.mmds/cache)."""
    from mmds.datasets.cache import load_cache

    c = load_cache(root)
    size = sum(f.stat().st_size for f in c.path.iterdir())
    out.print(f"cache {c.path}: {c.n_frames} frames, {len(c.image_keys)} image streams, {size / 2**20:.1f} MiB")


def _storage_options(pairs: list[str]) -> dict:
    opts = _options(pairs)
    if "endpoint_url" in opts:  # s3fs takes it inside client_kwargs
        opts.setdefault("client_kwargs", {})["endpoint_url"] = opts.pop("endpoint_url")
    return opts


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
) -> None:
    """Validate a dataset and publish it: content-addressed objects, then a manifest (written last)."""
    from mmds.datasets.publish import publish as run_publish

    with LazyBar(None, "bytes", "publishing", console) as advance:
        s = run_publish(root, url, check=not no_validate, storage_options=_storage_options(storage_option),
                        progress=advance)
    out.print(f"[bold green]published[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB) to {s['url']}: uploaded "
              f"{s['uploaded_files']} ({s['uploaded_bytes'] / 2**20:.1f} MiB) in {s['seconds']:.1f} s")
    out.print(f"fingerprint: {s['fingerprint']}")


@app.command()
def pull(
    url: Annotated[str, typer.Argument(help="Where a dataset was published.")],
    root: Annotated[str, typer.Argument(help="New (or empty) folder to download into.")],
    storage_option: Annotated[list[str], typer.Option("--storage-option", help="Backend option key=value.")]
    = [],  # noqa: B006
) -> None:
    """Download a published dataset; every file's sha256 is checked before the folder appears."""
    from mmds.datasets.publish import pull as run_pull

    with LazyBar(None, "bytes", "pulling", console) as advance:
        s = run_pull(url, root, storage_options=_storage_options(storage_option), progress=advance)
    out.print(f"[bold green]pulled[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB), all verified, in "
              f"{s['seconds']:.1f} s")
    out.print(f"dataset: {s['out']}")


@app.command(name="import")
def import_(
    bags: Annotated[list[str], typer.Argument(help="ROS 1 .bag files, ROS 2 bag folders (sqlite3 / MCAP) or .mcap "
                                              "files.")],
    inspect: Annotated[bool, typer.Option("--inspect", help="Only print topics, types, counts and rates; with "
                                          "--map, write a starter map there.")] = False,
    map_file: Annotated[str, typer.Option("--map", help="Map file (topic -> stream), YAML; default: map by "
                                          "message type.")] = "",
    fps: Annotated[float, typer.Option(help="Frame rate every stream is aligned to (default: the first image "
                                       "topic's rate).", show_default=False)] = 0.0,
    out_dir: Annotated[str, typer.Option("--out", help="New dataset folder.")] = "",
    split: Annotated[str, typer.Option(help="Episodes: bag (one per bag) or gap (all bags as one timeline, cut "
                                       "at time gaps). Default: the map's, else bag.")] = "",
    gap: Annotated[float, typer.Option("--gap", help="With --split gap: seconds without messages that end an "
                                       "episode (default: the map's, else 1.0).", show_default=False)] = 0.0,
    time_base: Annotated[str, typer.Option("--time", help="auto (header stamps when every message has one), "
                                           "header or receive.")] = "auto",
    skip_unknown: Annotated[bool, typer.Option("--skip-unknown", help="Leave out (and list) topics of unknown "
                                               "types or encodings, or that do not decode.")] = False,
    depth_max: Annotated[float, typer.Option("--depth-max", help="Depth video range in metres, deeper clips "
                                             "(default 10, or an mmds MCAP's own).", show_default=False)] = 0.0,
    codec: Annotated[str, typer.Option(help="RGB video codec: h264, libsvtav1 or hevc.")] = "h264",
    task: Annotated[str, typer.Option(help="LeRobot task string (default: the bag's name).")] = "",
    size: Annotated[str, typer.Option(help="Resize images to N x N or WxH pixels (camera intrinsics scaled; "
                                      "events keep the sensor's resolution). Default: as recorded.")] = "",
) -> None:
    """Turn ROS bags into mmds datasets (LeRobot v3 + event sidecar), aligned to one frame rate."""
    from mmds.rosimport.inspect import inspect_bags, starter_map, write_map

    if inspect:
        topics = inspect_bags(bags)
        chosen = starter_map(topics)["streams"]
        table = Table(title=f"{len(topics)} topics in {', '.join(bags)}")
        for col in ("topic", "type", "messages", "rate (Hz)", "becomes"):
            table.add_column(col, justify="right" if col in ("messages", "rate (Hz)") else "left")
        for t in topics:
            becomes = chosen[t.topic]["stream"] or "[dim]-[/]"
            table.add_row(t.topic, t.msgtype, str(t.count), f"{t.rate_hz:.1f}", becomes)
        out.print(table)
        if map_file:
            out.print(f"starter map: {write_map(topics, map_file)}")
        return
    from mmds.rosimport.importer import ImportConfig, import_bags

    if not out_dir:
        raise MmdsError("give --out DIR (a new folder for the dataset), or --inspect to only list the topics")
    cfg = ImportConfig(bags=tuple(bags), out=out_dir, map=map_file or None, fps=fps or None, split=split or None,
                       gap_s=gap or None, time=time_base, skip_unknown=skip_unknown, depth_max=depth_max or None,
                       codec=codec, task=task or None, size=_image_size(size) if size else None)
    with LazyBar(None, "messages", "importing", console) as advance:
        s = import_bags(cfg, progress=advance)
    if s["map_source"] == "by message type":
        chose = ", ".join(f"{t} -> {v['stream']}" for t, v in s["map"]["streams"].items())
        out.print(f"mapped by message type: {chose}")
    table = Table(title=f"alignment to {s['fps']:g} fps ({', '.join(s['time_base'])} time)")
    for col in ("topic", "stream", "align", "messages", "used", "error mean (ms)", "error max (ms)", "events",
                "dropped"):
        table.add_column(col, justify="left" if col in ("topic", "stream", "align") else "right")
    for r in s["streams"]:
        ev = r["align"] == "window"
        table.add_row(r["topic"], r["stream"], r["align"], str(r["messages"]), str(r["used"]),
                      f"{r['error']['mean_ms']:.2f}", f"{r['error']['max_ms']:.2f}", str(r["events"]) if ev else "",
                      str(r["events_dropped"]) if ev else "")
    out.print(table)
    for sk in s["skipped"]:
        out.print(f"[yellow]left out[/] {sk['topic']} ({sk['type']}): {sk['reason']}")
    if s["unmapped"]:
        out.print(f"[dim]not imported: {len(s['unmapped'])} topics ("
                  + ", ".join(f"{u['topic']}: {u['reason']}" for u in s["unmapped"][:6])
                  + (", ..." if len(s["unmapped"]) > 6 else "") + ")[/]")
    out.print(f"[bold green]imported[/] {s['episodes']} episodes, {s['frames']} frames, {s['events']} events, "
              f"{s['bytes'] / 2**20:.1f} MiB in {s['seconds']:.1f} s")
    out.print(f"dataset: {s['out']}  (look at it: mmds view {s['out']})")


def _image_size(value: str) -> tuple[int, int]:
    """``84`` -> (84, 84); ``128x96`` (width x height) -> (96, 128)."""
    try:
        parts = [int(v) for v in value.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2) or min(parts) < 1:
        raise MmdsError(f"--size {value!r}: expected N or WxH in pixels, e.g. 84 or 128x96")
    return (parts[0], parts[0]) if len(parts) == 1 else (parts[1], parts[0])


def _frames(value: str) -> int:
    """``100k`` / ``1.5M`` / ``20000`` -> frames."""
    v = value.strip().lower().replace("_", "")
    mult = {"k": 1_000, "m": 1_000_000}.get(v[-1:], 1)
    try:
        n = float(v[:-1] if mult > 1 else v) * mult
    except ValueError:
        raise MmdsError(f"--frames {value!r}: expected a number such as 100k, 500000 or 1M") from None
    return int(n)


@app.command(name="eval")
def eval_(
    encoder: Annotated[str, typer.Option(help="An exported encoder folder (e.g. runs/a2c/encoder), or scratch "
                                         "(fresh conv4 trained by RL), random (frozen untrained conv4), state, "
                                         "blind.")] = "scratch",
    mode: Annotated[str, typer.Option(help="frozen (features cached in the replay buffer) or finetune (DrQ-style: "
                                      "the critic trains the encoder).")] = "frozen",
    algo: Annotated[str, typer.Option(help="sac or ppo.")] = "sac",
    env: Annotated[str, typer.Option(help="Task id, dmc:<domain>-<task>.")] = "dmc:cartpole-swingup",
    modalities: Annotated[str, typer.Option(help="Image modalities for scratch / random (rgb,depth,events); an "
                                            "exported encoder brings its own.")] = "rgb,depth",
    cameras: Annotated[str, typer.Option(help="Cameras for scratch / random (default: the task's usual one).")]
    = "",
    size: Annotated[int, typer.Option(help="Image size for scratch / random.")] = 84,
    condition: Annotated[str, typer.Option(help="Training condition (see `mmds envs`).")] = "normal",
    eval_conditions: Annotated[str, typer.Option("--eval-conditions", help="Comma-separated evaluation "
                                                 "conditions (held-out ones included).")] = "normal",
    frames: Annotated[str, typer.Option(help="Environment frames per seed (action repeat included): 100k, 1M.")]
    = "100k",
    seeds: Annotated[int, typer.Option(help="Number of seeds.")] = 3,
    seed: Annotated[int, typer.Option(help="First seed.")] = 0,
    eval_every: Annotated[str, typer.Option("--eval-every", help="Frames between evaluations.")] = "10k",
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Deterministic episodes per evaluation "
                                               "and condition.")] = 10,
    action_repeat: Annotated[int, typer.Option("--action-repeat", help="0: the task's usual (cartpole 8).")] = 0,
    parallel: Annotated[int, typer.Option(help="Seeds run in this many processes.")] = 1,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")] = "auto",
    checkpoint_every: Annotated[str, typer.Option("--checkpoint-every", help="Frames between checkpoints.")]
    = "10k",
    out_dir: Annotated[str, typer.Option("--out", help="Run folder (new, or with --resume).")] = "runs/eval",
    resume: Annotated[bool, typer.Option("--resume", help="Continue every seed from its last checkpoint.")] = False,
    aux: Annotated[str, typer.Option("--aux", help="Train a method's losses jointly with SAC: ddm, dmr, deepmdp, "
                                     "curl, ae, a2c. With --encoder scratch the method's own encoder starts fresh "
                                     "(the DDM / DMR papers' protocol); with an exported encoder (--mode "
                                     "finetune) its pretraining run continues online.")] = "",
    aux_weight: Annotated[float, typer.Option("--aux-weight", help="Scales the --aux method's learning rate (it "
                                              "has its own Adam, which a loss weight would not change).")] = 1.0,
    aux_option: Annotated[list[str], typer.Option("--aux-option", help="Option of the --aux method key=value "
                                                  "(repeatable), e.g. mask_ratio=0.")] = [],  # noqa: B006
    option: Annotated[list[str], typer.Option("--option", help="Agent option key=value (repeatable), e.g. "
                                              "batch_size=256, lr=1e-3, num_envs=8.")] = [],  # noqa: B006
) -> None:
    """Train SAC or PPO on an encoder's features online; evaluate on several conditions over seeds."""
    from mmds.finetune import EvalConfig, evaluate

    cfg = EvalConfig(encoder=encoder, mode=mode, algo=algo, env=env, modalities=_csv(modalities),
                     cameras=_csv(cameras), size=size, condition=condition, eval_conditions=_csv(eval_conditions),
                     frames=_frames(frames), seeds=seeds, seed=seed, eval_every=_frames(eval_every),
                     eval_episodes=eval_episodes, action_repeat=action_repeat or None, parallel=parallel,
                     device=device, checkpoint_every=_frames(checkpoint_every), out=out_dir, resume=resume,
                     aux=aux, aux_weight=aux_weight, aux_options=_options(aux_option), options=_options(option))
    from mmds.finetune.runner import check

    check(cfg)
    with LazyBar(cfg.frames * seeds, "frames", f"{algo} on {encoder}", console, rate=True) as advance:
        summary = evaluate(cfg, progress=advance)
    for c, v in summary["final_return_mean"].items():
        vals = summary["final_return"][c]
        out.print(f"[bold green]final return[/] on {c}: {v:.1f} (seeds: {', '.join(f'{x:.1f}' for x in vals)})")
    out.print(f"run:     {summary['run']}")
    out.print(f"curves:  {summary['run']}/curves.png")
    out.print(f"policy:  {summary['run']}/seed_{summary['seeds'][0]}/policy (mmds collect --policy)")


@app.command()
def report(
    runs: Annotated[list[str], typer.Argument(help="Run folders of `mmds eval`.")],
    out_dir: Annotated[str, typer.Option("--out", help="Report folder.")] = "runs/report",
    reps: Annotated[int, typer.Option(help="Bootstrap resamples.")] = 2000,
) -> None:
    """Compare eval runs: final return mean ± std, IQM with 95% stratified-bootstrap CIs, all learning curves."""
    from mmds.finetune.report import report as run_report

    r = run_report(runs, out_dir, reps=reps)
    table = Table(title="final return (last evaluation)")
    for col in ("run", "condition", "seeds", "mean ± std", "IQM [95% CI]"):
        table.add_column(col, justify="left" if col in ("run", "condition") else "right")
    for row in r["rows"]:
        table.add_row(row["run"], row["condition"], str(row["seeds"]), f"{row['mean']:.1f} ± {row['std']:.1f}",
                      f"{row['iqm']:.1f} [{row['iqm_ci_low']:.1f}, {row['iqm_ci_high']:.1f}]")
    out.print(table)
    out.print(f"report: {r['out']} (report.md, report.csv, report.json)")
    out.print(f"figure: {r['figure']}")


def main() -> None:
    """Console-script entry point: user errors become one line and exit status 2."""
    try:
        app()
    except MmdsError as exc:
        console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
