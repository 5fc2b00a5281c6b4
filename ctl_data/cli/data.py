"""``ctl-data``: bags -> traction labels, gridmaps, wheel-contact samples, datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ctl_data import logs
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

data_app = make_app(
    "ctl-data", "Robot bags -> traction labels, gridmaps, wheel-contact samples, datasets.")


def _fmt_stamp(ns: int) -> str:
    import datetime as dt

    t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc)
    return f"{t:%Y-%m-%d %H:%M:%S.%f}"[:-3] + f" UTC ({ns / 1e9:.3f})"


@data_app.command()
@domain_errors
def info(
    bag: Annotated[Path, typer.Argument(help="Bag: .mcap file, rosbag2 folder, ROS 1 .bag")],
) -> None:
    """Print storage, duration, start/end and per topic its type, count and rate."""
    from ctl_data.bags import bag_info

    i = bag_info(bag)
    typer.echo(f"Files:        {i.path}")
    typer.echo(f"Storage:      {i.storage}")
    typer.echo(f"Duration:     {i.duration_s:.3f} s")
    typer.echo(f"Start:        {_fmt_stamp(i.start_ns)}")
    typer.echo(f"End:          {_fmt_stamp(i.end_ns)}")
    typer.echo(f"Messages:     {i.message_count}")
    typer.echo(f"Topics:       {len(i.topics)}")
    width = max((len(t.name) for t in i.topics), default=5)
    twidth = max((len(t.msgtype) for t in i.topics), default=4)
    typer.echo(f"  {'topic':<{width}}  {'type':<{twidth}}  {'count':>8}  {'rate (Hz)':>9}")
    for t in i.topics:
        typer.echo(f"  {t.name:<{width}}  {t.msgtype:<{twidth}}  {t.count:>8}  {t.rate_hz:>9.2f}")


@data_app.command()
@domain_errors
def simulate(
    env: Annotated[str, typer.Option(help="park, gravel, sand, bikepath, forest, mixed.")] = "park",
    duration: Annotated[str, typer.Option(help="Seconds of driving.")] = "120",
    seed: Annotated[int, typer.Option(help="Seed of the world, driver and noise.")] = 0,
    route: Annotated[int, typer.Option(help="Which drive of the world: 0 its own (as before), "
                                       "1, 2, ... other drives of the same world (another start, "
                                       "driver and noise).")] = 0,
    routes: Annotated[int, typer.Option(min=1, help="With --all: drives 0 .. N-1 of each world, "
                                        "to DIR/<env>-r<k>.mcap (1: DIR/<env>.mcap).")] = 1,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output .mcap file.")] = None,
    all_dir: Annotated[
        Path | None, typer.Option("--all", help="Write all six environments to DIR/<env>.mcap.")
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace existing outputs.")] = False,
    workers: Annotated[int, typer.Option(min=0, help="Render processes (0: up to 2; on Ray, "
                                         "per task, 0: 1).")] = 0,
    executor: Annotated[str, typer.Option(
        "--executor", help="With --all: local (one environment after the other) or ray (one "
        "task per environment; pip install 'ctl[ray]').")] = "local",
    ray_address: RayAddressOpt = None,
    pipeline: PipelineOpt = "sim",
    set_: SetOpt = None,
) -> None:
    """Simulate a drive and write a bare MCAP bag (+ <bag>.truth.npz ground truth)."""
    from ctl_data.errors import ConfigError
    from ctl_data.pipeline_file import load_pipeline
    from ctl_data.sim import (
        SimOptions,
        check_env,
        options_from_pipeline,
        parse_duration,
        record,
        record_all,
    )

    secs = parse_duration(duration)
    spec = executor_spec(executor, None, ray_address)
    if all_dir is None and spec.kind != "local":
        raise ConfigError(f"simulate: --executor {executor} runs --all (one task per "
                          "environment); one bag is simulated here")
    if all_dir is None:
        check_env(env)
    if all_dir is None and out is None:
        raise ConfigError("simulate: give --out FILE.mcap (or --all DIR for every environment)")
    if routes > 1 and all_dir is None:
        raise ConfigError(f"simulate: --routes {routes} records several drives with --all DIR; "
                          "for one bag give --route K")
    if route and all_dir is not None:
        raise ConfigError(f"simulate: --route {route} is for one bag (--out); with --all give "
                          "--routes N")
    opts, topics = options_from_pipeline(load_pipeline(pipeline, set_ or []),
                                         SimOptions(workers=workers))
    import time

    t0 = time.perf_counter()

    def done(p: Path) -> None:
        typer.echo(f"{p}: {secs:g} s simulated in {time.perf_counter() - t0:.0f} s "
                   f"(truth: {p.name}.truth.npz)")

    if out is not None and all_dir is None:
        done(record(env, out, secs, seed, overwrite, opts, topics, route))
    else:
        from ctl_data.locks import output_lock

        folder = all_dir or Path("bags")
        with output_lock(folder, "simulate --all"):  # one writer of the folder at a time
            record_all(folder, secs, seed, overwrite, opts, topics, done=done, executor=spec,
                       routes=routes)


@data_app.command("init-pipeline")
@domain_errors
def init_pipeline_cmd(
    bag: Annotated[Path, typer.Argument(help="A bag of the robot (.mcap, rosbag2 folder, .bag).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Pipeline YAML to write (never "
                                      "overwritten), e.g. pipelines/myrobot.yaml.")],
    name: Annotated[str | None, typer.Option(help="Pipeline name (default: --out's stem).")]
    = None,
) -> None:
    """Write a first pipeline for BAG's robot: topics, frames and limits read off the bag."""
    from ctl_data.init_pipeline import init_pipeline

    d = init_pipeline(bag, out, name)
    typer.echo(f"{out}: pipeline {d.name!r} for {bag}")
    for key in ("odom", "cmd", "cloud", "image", "camera_info"):
        off = " (commented out: geometry only)" if key in ("image", "camera_info") and \
            d.topic(key) else ""
        typer.echo(f"  {key + ':':<13}{d.topic(key) or '(none)'}{off}")
    typer.echo(f"  {'frames:':<13}{d.odom_frame} -> {d.base_frame}")
    if d.drive is not None:
        from ctl_data.init_pipeline.drive import summary

        typer.echo(f"  {'drive:':<13}{summary(d.drive)} (see the file's traction section)")
    if d.notes:
        typer.echo(f"  not decided: {', '.join(n.key for n in d.notes)} (see the file's "
                   "comments)")
    typer.echo(f"next: ctl-data extract {bag} --pipeline {out}")


@data_app.command()
@domain_errors
def extract(
    bags: Annotated[list[Path], typer.Argument(help="Bags (.mcap, rosbag2 folder, ROS 1 .bag).")],
    pipeline: Annotated[
        str | None,
        typer.Option("--pipeline", "-p", help="Pipeline YAML, or a shipped name (sim, jackal, "
                     "neato). Default: sim for a bag ctl-data simulate wrote; for any other bag "
                     "the pipeline init-pipeline writes for it (saved as DIR/pipeline.yaml)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o",
                     help="Output folder (one bag), or parent of one folder per bag."),
    ] = None,
    stages: Annotated[
        str | None,
        typer.Option(help="Comma-separated: traction, elevation, visual, snapshots, contacts "
                     "(default: every stage the bag has inputs for)."),
    ] = None,
    workers: Annotated[int | None, typer.Option(min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    set_: SetOpt = None,
    debug_mcap: Annotated[
        bool, typer.Option("--debug-mcap", help="Also write DIR/gridmaps.mcap (map layers as "
                           "nav_msgs/OccupancyGrid, labels) to open in Foxglove with the bag.")
    ] = False,
    overwrite: Annotated[
        bool, typer.Option(help="Replace another bag's extraction in the output folder.")
    ] = False,
) -> None:
    """Extract traction labels (states), gridmaps and wheel-contact samples from bags."""
    from ctl_data.openmp import prefer_passive_wait

    prefer_passive_wait()  # before torch loads (ctl_data/openmp.py)
    from ctl_data.extract import bag_id, extract_many, parse_stages
    from ctl_data.extract.run import result_line
    from ctl_data.pipeline_file import load_pipeline

    quiet = logs.current().quiet
    spec = executor_spec(executor, workers, ray_address)
    chosen = parse_stages(stages)
    dest = out or (Path("extracted") / bag_id(bags[0]) if len(bags) == 1 else Path("extracted"))
    pipeline_for = None
    if pipeline is None:  # each bag's own: sim for a simulated bag, else init-pipeline's
        from ctl_data.init_pipeline import pipeline_for_bag

        pipeline_for = pipeline_for_bag
    cfg = load_pipeline(pipeline, set_ or [])  # None: sim, which only sizes the jobs then
    results = extract_many(bags, cfg, dest, chosen, progress=not quiet, debug_mcap=debug_mcap,
                           overwrite=overwrite, executor=spec, pipeline_for=pipeline_for,
                           overrides=set_ or [])
    for r in results:
        if r.pipeline_line is not None and not quiet:  # -q: the manifest says it
            typer.echo(f"{r.out_dir}: no --pipeline: {r.pipeline_line}"
                       + (f"; saved as {r.pipeline_file}" if r.pipeline_file else ""))
        typer.echo(f"{r.out_dir}: {result_line(r)}")
        for stage, why in r.skipped.items():
            typer.echo(f"  skipped {stage}: {why}")
        for key, adj in r.manifest.get("adjusted", {}).items():
            typer.echo(f"  {key} = {adj['value']}: {adj['why']}")


@data_app.command("build-dataset")
@domain_errors
def build_dataset_cmd(
    envs: Annotated[
        list[str] | None,
        typer.Argument(help="NAME=PATHS per environment: bags or extracted folders, globs, "
                       "comma-separated (e.g. d1=bags/park_*.mcap d2=bags/river.mcap)."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder (datasets/NAME).")] = \
        Path("datasets/dataset"),
    pipeline: PipelineOpt = "sim",
    envs_file: Annotated[
        Path | None, typer.Option("--envs", help="YAML: environment name -> path or paths.")
    ] = None,
    work: Annotated[
        Path | None,
        typer.Option(help="Folder for extracted bags (default: <out parent>/_extracted/<NAME>)."),
    ] = None,
    workers: Annotated[int | None, typer.Option(min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing dataset.")] = False,
    set_: SetOpt = None,
) -> None:
    """Extract (cached) and split wheel-contact samples into a Hive-partitioned dataset."""
    from ctl_data.openmp import prefer_passive_wait

    prefer_passive_wait()  # before torch loads (ctl_data/openmp.py)
    from ctl_data.datasets import build_dataset, load_envs_yaml, merge_envs, parse_env_args
    from ctl_data.pipeline_file import load_pipeline

    quiet = logs.current().quiet
    spec = executor_spec(executor, workers, ray_address)
    cfg = load_pipeline(pipeline, set_ or [])
    groups = [parse_env_args(envs or [])]
    if envs_file is not None:
        groups.append(load_envs_yaml(envs_file))
    card = build_dataset(out, merge_envs(*groups), cfg, work=work, overwrite=overwrite,
                         progress=not quiet, executor=spec)
    total = sum(e["samples_total"] for e in card["envs"].values())
    typer.echo(f"{out}: {len(card['envs'])} environment(s), {total} samples "
               f"(split {card['split']['split']}"
               + (", IN-SAMPLE: val/test share states with train" if card.get("in_sample")
                  else "") + f"); card: {out / '_card.json'}")


@data_app.command("show-labels")
@domain_errors
def show_labels_cmd(
    out_dir: Annotated[Path, typer.Argument(help="Extraction folder (has states.parquet).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG to write.")] = Path("labels.png"),
) -> None:
    """Draw the traction labels over time: command, followed command, measured velocity and xi
    per axis, with the flagged states shaded."""
    from ctl_data.traction.picture import show_labels

    drawn = show_labels(out_dir, out)
    flags = ", ".join(f"{k} {v:.0%}" for k, v in drawn["xi_x"].items() if v)
    typer.echo(f"{out}: {drawn['states']} states over {drawn['seconds']:.1f} s"
               + (f"; flagged (x): {flags}" if flags else "; no flags"))


@data_app.command("show-map")
@domain_errors
def show_map(
    out_dir: Annotated[Path, typer.Argument(help="Extraction folder (has gridmaps.parquet).")],
    stamp: Annotated[str, typer.Option("--stamp", "-t", help="Time: seconds, nanoseconds, or "
                                       "+seconds after the bag's start; within the bag's "
                                       "snapshots.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG to write.")] = Path("map.png"),
    pipeline: Annotated[
        str | None,
        typer.Option("--pipeline", "-p", help="Pipeline for the robot geometry (default: the "
                     "one stored in DIR/manifest.json)."),
    ] = None,
    set_: SetOpt = None,
) -> None:
    """Render every layer of the snapshot nearest a stamp, with the robot and its wheels: units
    and a colour bar per layer, empty cells hatched."""
    from ctl_data.maps import show_map as render_map

    shown = render_map(out_dir, stamp, out, pipeline, set_ or [])
    snap = shown.snapshot
    what = "robot and wheels" if shown.wheels else "centre only (no states.parquet pose near it)"
    typer.echo(f"{out}: snapshot at {snap.stamp / 1e9:.3f} s ({shown.after_start_s:+.1f} s "
               f"after the bag's start), centre ({snap.center_x:.2f}, {snap.center_y:.2f}) m, "
               f"{len(snap.layers)} layers, {what}")
