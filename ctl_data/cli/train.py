"""``ctl-train``: the feature encoder, continual training, evaluation, reports, navigation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ctl_data.cli.app import (
    WORKERS_HELP,
    ExecutorOpt,
    PipelineOpt,
    RayAddressOpt,
    SetOpt,
    domain_errors,
    executor_spec,
    make_app,
)

train_app = make_app(
    "ctl-train", "Feature encoder and continual traversability training, evaluation, reports.")


@train_app.command("encoder")
@domain_errors
def train_encoder_cmd(
    bags: Annotated[list[Path], typer.Argument(help="Bags whose images the encoder learns from")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Encoder folder, e.g. encoders/NAME")],
    pipeline: PipelineOpt = "sim",
    method: Annotated[str, typer.Option("--method", help="ae (autoencoder) or pca")] = "ae",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing encoder")]
    = False,
    set_: SetOpt = None,
) -> None:
    """Train the frozen latent encoder (patch tokens -> p) on the images of BAGs."""
    from ctl_data.pipeline_file import load_pipeline
    from ctl_data.visual.training import train_encoder

    cfg = load_pipeline(pipeline, set_ or [])
    rep = train_encoder(cfg, bags, out, method, overwrite=overwrite)  # type: ignore[arg-type]
    r, bb = rep.result, rep.metadata["backbone"]
    random = " (random init)" if bb["random_init"] else ""
    typer.echo(f"Encoder:      {rep.out} ({rep.method}, {bb['token_dim']} -> "
               f"{rep.metadata['latent_dim']})")
    typer.echo(f"Backbone:     {bb['backbone']}{random}, {bb['precision']}")
    typer.echo(f"Tokens:       {rep.n_tokens} ({r.n_train} train, {r.n_val} held out) from "
               f"{sum(b.images_used for b in rep.bags)} images of {len(rep.bags)} bag(s)")
    if r.loss_curve:
        typer.echo(f"Loss:         {r.loss_curve[0]:.4f} (first epoch) -> "
                   f"{r.loss_curve[-1]:.4f} (last)")
    typer.echo(f"Reconstruction error (held out): normalised MSE {r.mse:.4f}, "
               f"variance explained {r.variance_explained:.3f}")
    typer.echo(f"Weights sha256: {rep.metadata['weights_sha256']}")


# ---------------------------------------------------------------- ctl-train (continual trainer)

TrainSetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a train config key: train.dotted.key=value "
                 "(repeatable), e.g. train.method.tau=2.0."),
]


@train_app.command()
@domain_errors
def continual(
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder (_card.json, env=*/split=*).")
    ],
    seq: Annotated[str, typer.Option("--seq", help="Environments in order: d1..d5 or d1,d3,d5.")],
    method: Annotated[
        list[str] | None,
        typer.Option("--method", help="Required (except with --from, where the checkpoint's is "
                     "the default): a method (`ctl-train methods` lists them), a comma list, "
                     "or all; repeatable.", show_default=False),
    ] = None,
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Seeds 0..N-1.")] = 10,
    budget: Annotated[str, typer.Option("--budget", help="paper, quick or benchmark.")] = "paper",
    out: Annotated[Path, typer.Option("--out", help="Parent folder of runs.")] = Path("runs"),
    run_id: Annotated[str | None, typer.Option("--run-id", help="Run folder name.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run.")] = False,
    from_: Annotated[
        Path | None,
        typer.Option("--from", help="Continue from a stage checkpoint runs/ID/METHOD/seed-S/"
                     "stage-I-NAME on new data."),
    ] = None,
    workers: Annotated[int | None, typer.Option("--workers", min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    seed_mode: Annotated[
        str,
        typer.Option("--seed-mode", help="vectorised: a method's seeds train together in one "
                     "batched model (default); per-seed: one job per seed. Same numbers."),
    ] = "vectorised",
    seed_block: Annotated[
        int | None,
        typer.Option("--seed-block", min=1, help="vectorised: at most this many seeds per job "
                     "(one task each with --executor ray); default all of a method's seeds. "
                     "Same numbers."),
    ] = None,
    progress: Annotated[
        bool | None,
        typer.Option("--progress/--no-progress", help="A bar with the ETA over stages, seeds and "
                     "epochs on stderr (default: where stderr is a terminal and not -q); -v "
                     "logs every epoch's losses.", show_default=False),
    ] = None,
    set_: TrainSetOpt = None,
) -> None:
    """Train T (and R) stage by stage over --seq for each method and seed; write checkpoints,
    metrics.json and report.md. --method is required unless continuing with --from."""
    from ctl_data.train.config import build_train_config
    from ctl_data.train.continual import RunRequest, parse_seq, run_continual
    from ctl_data.train.registry import parse_methods

    cfg = build_train_config(budget, set_ or [])
    req = RunRequest(data_dir=data, seq=parse_seq(seq),
                     methods=parse_methods(",".join(method)) if method else None,
                     seeds=list(range(seeds)), cfg=cfg, out=out, run_id=run_id, resume=resume,
                     from_ckpt=from_, workers=workers or 1, seed_mode=seed_mode,
                     seed_block=seed_block,
                     executor=executor_spec(executor, workers, ray_address),
                     progress=progress)
    run_continual(req)


@train_app.command("methods")
@domain_errors
def methods_cmd() -> None:
    """List the continual methods: extra loss term, memory kept, recall model, reference, and
    whether ``--method all`` runs it."""
    from ctl_data.train.registry import registered

    rows = [(m.name, m.label, m.term_kind, "none" if m.memory_free else "data",
             "yes" if m.uses_recall else "no", m.reference, "yes" if m.in_all else "no")
            for m in registered()]
    head = ("method", "label", "extra term", "memory", "recall", "reference", "in all")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())


@train_app.command()
@domain_errors
def evaluate(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    data: Annotated[Path, typer.Option("--data", help="Dataset folder.")],
    env: Annotated[str, typer.Option("--env", help="Environments: d1,d2 or d1..d5.")],
    split: Annotated[str, typer.Option("--split", help="train, val or test.")] = "test",
) -> None:
    """Print the ensemble NLL (stage-1 z-scored targets) per environment."""
    from ctl_data.train.continual import parse_seq
    from ctl_data.train.evaluate import evaluate_checkpoint

    for name, value in evaluate_checkpoint(checkpoint, data, parse_seq(env), split).items():
        typer.echo(f"{name}\t{value:.4f}")


@train_app.command()
@domain_errors
def predict(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    samples: Annotated[Path, typer.Argument(help="Parquet with the checkpoint's phi/v columns.")],
    out: Annotated[Path, typer.Option("--out", help="Output Parquet.")] = Path("pred.parquet"),
) -> None:
    """Write mu, s2_ale, s2_epi per label (label units) next to the input columns."""
    from ctl_data.train.evaluate import predict_file

    typer.echo(str(predict_file(checkpoint, samples, out)))


@train_app.command()
@domain_errors
def export(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    out: Annotated[Path, typer.Option("--out", help="File to write, e.g. model.onnx.")],
    fmt: Annotated[str, typer.Option("--format", help="Format: onnx (pip install "
                                     "'ctl[export]').")] = "onnx",
) -> None:
    """Write the checkpoint's ensemble as one ONNX graph: inputs phi and v (float32, N rows, the
    checkpoint's column order), outputs mean, var_ale and var_epi in label units (as predict),
    the z-scoring inside, the columns, units, tau and velocity limits in its metadata."""
    from ctl_data.train.export import export_checkpoint, exported_sha256

    path = export_checkpoint(checkpoint, out, fmt)
    typer.echo(f"{path} (sha256 {exported_sha256(path)})")


@train_app.command()
@domain_errors
def compare(
    run_a: Annotated[Path, typer.Argument(help="First run folder.")],
    run_b: Annotated[Path, typer.Argument(help="Second run folder.")],
) -> None:
    """Print two runs side by side: adaptation and forgetting per method."""
    from ctl_data.train.evaluate import compare_runs

    for line in compare_runs(run_a, run_b):
        typer.echo(line)


@train_app.command()
@domain_errors
def navigate(
    checkpoints: Annotated[
        list[Path] | None,
        typer.Argument(help="Stage checkpoints to drive (runs/ID/METHOD/seed-S/stage-I-NAME).")
    ] = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder (nav.json, nav.md, "
                                      "figures).")] = Path("nav"),
    env: Annotated[str, typer.Option("--env", help="Simulated environment with a trail.")] = "park",
    trials: Annotated[int, typer.Option("--trials", min=1, help="Start/goal pairs (the same "
                                        "for every method).")] = 3,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the pairs and the noise.")] = 0,
    world_seed: Annotated[int, typer.Option("--world-seed", help="`simulate --seed` of the "
                                            "training bags: the same world.")] = 0,
    pipeline: Annotated[str, typer.Option("--pipeline", help="Pipeline of the simulated robot "
                                          "(file or name).")] = "sim",
    references: Annotated[bool, typer.Option("--references/--no-references",
                                             help="Also drive the oracle and constant-traction "
                                             "references.")] = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier nav.json "
                                            "in --out.")] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a navigation key: nav.dotted.key=value "
                     "(repeatable), e.g. nav.cost.w_slip=5."),
    ] = None,
    workers: Annotated[int | None, typer.Option("--workers", min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> None:
    """Drive each checkpoint in the simulator (MPPI over its online map, paper IV.F) and the
    references through the same start/goal pairs; write nav.json, nav.md and the paths.
    Checkpoints of one method at several training seeds make one Table IV row with intervals;
    the trials run on --workers processes or on Ray, with the same results."""
    from ctl_data.nav import NavRequest, build_nav_config
    from ctl_data.nav import navigate as run_navigation

    cfg = build_nav_config(set_ or [])
    path = run_navigation(NavRequest(list(checkpoints or []), out, env, trials, seed, world_seed,
                                     pipeline, references, overwrite, cfg,
                                     executor_spec(executor, workers, ray_address)))
    typer.echo(str(path))


@train_app.command("predict-map")
@domain_errors
def predict_map_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    extraction: Annotated[Path, typer.Argument(help="Extraction folder (gridmaps.parquet; "
                                               "states.parquet for the robot's own motion).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("tractionmap"),
    speed: Annotated[float | None, typer.Option("--speed", help="Forward speed, m/s: vx and "
                                                "v_cmd (default: each snapshot's state's).")]
    = None,
    yaw_rate: Annotated[float | None, typer.Option("--yaw-rate", help="Yaw rate, rad/s: wz "
                                                   "and w_cmd (default: the state's).")] = None,
    heading: Annotated[float | None, typer.Option("--heading", help="Heading, rad, odometry "
                                                  "frame (default: the state's yaw).")] = None,
    tau: Annotated[float | None, typer.Option("--tau", help="Threshold of the unfamiliar layer "
                                              "(default: the checkpoint's train.method.tau).")]
    = None,
    pictures: Annotated[int | None, typer.Option("--pictures", help="Snapshots drawn as PNG "
                                                 "(default 3).")] = None,
    pipeline: Annotated[str | None, typer.Option("--pipeline", "-p", help="Pipeline for the "
                                                 "robot geometry and odometry frame (default: "
                                                 "the extraction's own).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace earlier outputs.")]
    = False,
) -> None:
    """Predict traction, aleatoric and epistemic variance and the tau filter's verdict at every
    cell of every snapshot (the robot's base placed there); write tractionmaps.parquet,
    tractionmaps.mcap (foxglove.Grid) and pictures."""
    from ctl_data.traction_map.config import traction_map_config
    from ctl_data.traction_map.run import predict_map

    cfg = traction_map_config(speed=speed, yaw_rate=yaw_rate, heading=heading, tau=tau,
                              pictures=pictures)
    res = predict_map(checkpoint, extraction, out, cfg, overwrite, pipeline)
    skipped = f", {res.skipped} skipped (no state near)" if res.skipped else ""
    typer.echo(f"{res.parquet}: {res.snapshots} snapshot(s){skipped}, tau {res.tau:g}, "
               f"{res.seconds_per_snapshot * 1e3:.1f} ms per snapshot")
    typer.echo(f"{res.mcap}: foxglove.Grid on {cfg.topic} (open it with the bag)")
    for p in res.pictures:
        typer.echo(str(p))
