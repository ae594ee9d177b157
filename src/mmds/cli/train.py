"""Training commands: ``pretrain``, ``probe``, ``eval`` and ``report`` (registered on :data:`app`)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from mmds.cli.app import app
from mmds.cli.common import ConfigOpt, JsonOpt, console, emit, out, spread_text, warn
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError
from mmds.values import csv, image_size, options
from mmds.values import frames as parse_frames


@app.command()
def pretrain(
    method: Annotated[str, typer.Argument(help=__import__("mmds.pretrain.registry", fromlist=["help_text"])
                                          .help_text())],  # every registered method (read without torch)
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
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Pretrain a visual encoder offline on a recorded dataset; exports DIR/encoder."""
    from mmds.pretrain import PretrainConfig
    from mmds.pretrain import pretrain as run_pretrain

    cfg = PretrainConfig(method=method, data=data, encoder=encoder, steps=steps, batch_size=batch_size or None,
                         lr=lr or None, frame_stack=frame_stack, streams=csv(streams) or None, out=out_dir,
                         resume=resume, seed=seed, device=device, no_attention=no_attention,
                         checkpoint_every=checkpoint_every, precision=precision, compile=compile_,
                         compile_backend=compile_backend, tensorboard=tensorboard, holdout=holdout,
                         options=options(option))
    with LazyBar(steps, "steps", f"pretraining {method}", console, rate=True) as advance:
        summary = run_pretrain(cfg, progress=advance)
    if "rank" in summary:  # a non-zero torchrun rank: rank 0 reports
        return
    if as_json:
        return emit(summary)
    final = summary.get("final") or {}
    shown = ", ".join(f"{k} {v:.4g}" for k, v in final.items() if k not in ("step", "time"))
    out.print(f"[bold green]pretrained[/] {method}/{summary['encoder']}: {summary['steps']} steps in "
              f"{summary['seconds']:.1f} s" + (f" ({shown})" if shown else "")
              + f", data wait {100 * summary['data_wait_fraction']:.1f}%"
              + (f", {summary['world_size']} processes" if summary["world_size"] > 1 else ""))
    out.print(spread_text(summary["feature_spread"]))
    warn(summary["warnings"])
    out.print(f"encoder: {summary['encoder_path']}")


@app.command()
def probe(
    encoder: Annotated[str, typer.Argument(help="An exported encoder folder (e.g. runs/a2c/encoder).")],
    data: Annotated[str, typer.Option(help="Dataset to probe on (its last episodes are held out).")] = "",
    holdout: Annotated[float, typer.Option(help="Fraction of episodes held out.")] = 0.3,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    out_file: Annotated[str, typer.Option("--out", help="Also write the report as JSON here.")] = "",
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Linear probe from frozen features to the physics state: R^2 per state dimension on held-out episodes."""
    from mmds.pretrain.probe import probe as run_probe

    if not data:
        raise MmdsError("--data is required: the dataset to probe on")
    r = run_probe(encoder, data, holdout=holdout, device=device, out=out_file or None)
    if as_json:
        return emit(r)
    table = Table(title=f"linear probe of {r['method']} ({r['train_episodes']} train / {r['test_episodes']} "
                  "held-out episodes)")
    table.add_column("physics dim")
    table.add_column("R^2", justify="right")
    for k, v in r["r2"].items():
        table.add_row(k, f"{v:.3f}")
    table.add_row("[bold]mean[/]", f"[bold]{r['r2_mean']:.3f}[/]")
    out.print(table)


@app.command(name="eval")
def eval_(
    encoder: Annotated[str, typer.Option(help="An exported encoder folder (e.g. runs/a2c/encoder), or scratch "
                                         "(fresh conv4 trained by RL), got (fresh goal-guided transformer, GoT-SAC), "
                                         "random (frozen untrained conv4), state, blind.")] = "scratch",
    mode: Annotated[str, typer.Option(help="frozen (features cached in the replay buffer) or finetune (DrQ-style: "
                                      "the critic trains the encoder).")] = "frozen",
    algo: Annotated[str, typer.Option(help="sac or ppo.")] = "sac",
    env: Annotated[str, typer.Option(help="Task id, dmc:<domain>-<task> or nav:pointgoal.")] = "dmc:cartpole-swingup",
    modalities: Annotated[str, typer.Option(help="Image modalities (rgb,depth,events; gray for --encoder got). "
                                            "Default: an exported encoder's own streams; rgb,depth for scratch / "
                                            "random / got.", show_default=False)] = "",
    cameras: Annotated[str, typer.Option(help="Cameras for scratch / random (default: the task's usual one).")]
    = "",
    size: Annotated[str, typer.Option(help="Image size for scratch / random / got: N or WxH pixels (default 84; "
                                      "nav 160x128).", show_default=False)] = "",
    frame_stack: Annotated[int, typer.Option("--frame-stack", help="Frames stacked for scratch / random / got "
                                             "(0: 3, got 1; 4 with rgb gives GoT's 4RGB).")] = 0,
    fusion: Annotated[str, typer.Option(help="--encoder got: early, parallel or late (Depth Matters §3.4).")]
    = "early",
    encoder_option: Annotated[list[str], typer.Option("--encoder-option", help="Build option of scratch / got "
                                                      "key=value (repeatable), e.g. width=128.")] = [],  # noqa: B006
    env_option: Annotated[list[str], typer.Option("--env-option", help="Task option key=value (repeatable), e.g. "
                                                  "actions=discrete, collision=count.")] = [],  # noqa: B006
    condition: Annotated[str, typer.Option(help="Training condition (see `mmds envs`).")] = "normal",
    eval_conditions: Annotated[str, typer.Option("--eval-conditions", help="Comma-separated evaluation "
                                                 "conditions (held-out ones included).")] = "normal",
    frames: Annotated[str, typer.Option(help="Environment frames per seed (action repeat included): 100k, 1M.")]
    = "100k",
    seeds: Annotated[int, typer.Option(help="Number of seeds.")] = 3,
    seed: Annotated[int, typer.Option(help="First seed.")] = 0,
    eval_every: Annotated[str, typer.Option("--eval-every", help="Frames between evaluations (default 10k; nav "
                                            "15k, about 50 episodes).", show_default=False)] = "",
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Deterministic episodes per evaluation "
                                               "and condition (0: 10; nav 50).")] = 0,
    action_repeat: Annotated[int, typer.Option("--action-repeat", help="0: the task's usual (cartpole 8).")] = 0,
    parallel: Annotated[int, typer.Option(help="Seeds run in this many processes.")] = 1,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")] = "auto",
    checkpoint_every: Annotated[str, typer.Option("--checkpoint-every", help="Frames between checkpoints.")]
    = "10k",
    out_dir: Annotated[str, typer.Option("--out", help="Run folder (new, or with --resume).")] = "runs/eval",
    resume: Annotated[bool, typer.Option("--resume", help="Continue every seed from its last checkpoint.")] = False,
    aux: Annotated[str, typer.Option("--aux", help="Train a method's losses jointly with SAC: " + ", ".join(
                                     __import__("mmds.pretrain.registry", fromlist=["aux_names"]).aux_names())
                                     + ". With --encoder scratch the method's own encoder starts fresh "
                                     "(the DDM / DMR papers' protocol); with an exported encoder (--mode "
                                     "finetune) its pretraining run continues online.")] = "",
    aux_weight: Annotated[float, typer.Option("--aux-weight", help="Scales the --aux method's learning rate (it "
                                              "has its own Adam, which a loss weight would not change).")] = 1.0,
    aux_option: Annotated[list[str], typer.Option("--aux-option", help="Option of the --aux method key=value "
                                                  "(repeatable), e.g. mask_ratio=0.")] = [],  # noqa: B006
    option: Annotated[list[str], typer.Option("--option", help="Agent option key=value (repeatable), e.g. "
                                              "batch_size=256, lr=1e-3, num_envs=8.")] = [],  # noqa: B006
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Train SAC or PPO on an encoder's features online; evaluate on several conditions over seeds."""
    from mmds.finetune import EvalConfig, evaluate

    hw = image_size(size) if size else (0, 0)
    cfg = EvalConfig(encoder=encoder, mode=mode, algo=algo, env=env, modalities=csv(modalities),
                     cameras=csv(cameras), size=hw[0] if hw[0] == hw[1] else hw, frame_stack=frame_stack,
                     fusion=fusion, encoder_options=options(encoder_option), env_options=options(env_option),
                     condition=condition,
                     eval_conditions=csv(eval_conditions), frames=parse_frames(frames), seeds=seeds, seed=seed,
                     eval_every=parse_frames(eval_every) if eval_every else 0,
                     eval_episodes=eval_episodes, action_repeat=action_repeat or None, parallel=parallel,
                     device=device, checkpoint_every=parse_frames(checkpoint_every), out=out_dir, resume=resume,
                     aux=aux, aux_weight=aux_weight, aux_options=options(aux_option), options=options(option))
    from mmds.finetune.runner import check

    check(cfg)
    with LazyBar(cfg.frames * seeds, "frames", f"{algo} on {encoder}", console, rate=True) as advance:
        summary = evaluate(cfg, progress=advance)
    if as_json:
        return emit(summary)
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
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Compare eval runs: final return mean ± std, IQM with 95% stratified-bootstrap CIs, all learning curves."""
    from mmds.finetune.report import report as run_report

    r = run_report(runs, out_dir, reps=reps)
    if as_json:
        return emit(r)
    print_report(r)


def print_report(r: dict) -> None:
    """The report's table and where its files are."""
    from mmds.finetune.report import report_columns

    cols = report_columns(r["rows"])  # the env families' metrics (nav: success, SPL, collisions)
    table = Table(title="final return (last evaluation)")
    for col in ("run", "condition", "seeds", "mean ± std", "IQM [95% CI]", *cols.values()):
        table.add_column(col, justify="left" if col in ("run", "condition") else "right")
    for row in r["rows"]:
        extra = [f"{row[f'{k}_mean']:.2f} ± {row[f'{k}_std']:.2f}" if row.get(f"{k}_mean") is not None else "–"
                 for k in cols]
        table.add_row(row["run"], row["condition"], str(row["seeds"]), f"{row['mean']:.1f} ± {row['std']:.1f}",
                      f"{row['iqm']:.1f} [{row['iqm_ci_low']:.1f}, {row['iqm_ci_high']:.1f}]", *extra)
    out.print(table)
    out.print(f"report: {r['out']} (report.md, report.csv, report.json)")
    out.print(f"figures: {', '.join(r['figures'])}")
