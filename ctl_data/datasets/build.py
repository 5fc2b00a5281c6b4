"""``build_dataset``: environments of bags / extracted folders -> a Hive-partitioned dataset.

The layout is :mod:`ctl_data.datasets.write`'s (``env=<name>/split=<split>/part-0.parquet``,
``_pipeline.yaml``, ``_card.json`` last).

The dataset is built in a temporary folder beside the target and renamed into place, so a
reader never sees half a dataset; an existing dataset (a folder with a card) is refused unless
``overwrite``, and replaced only once the new one is complete (exchanged in one step: the path
holds the old dataset or the new one at every moment). Bags are extracted (cached) into
``work`` (default ``<parent>/_extracted/<NAME>/``, outside the dataset so that
``NAME/**/*.parquet`` globs see the dataset files only).
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ctl_data import checked
from ctl_data.atomic import atomic_folder, file_sha256
from ctl_data.config import PipelineConfig, digest
from ctl_data.contacts import DROP_REASONS
from ctl_data.datasets.dedupe import (
    check_held_out,
    dedupe_rows,
    feature_columns,
    feature_keys,
    held_out_stats,
    state_keys,
)
from ctl_data.datasets.inputs import (
    check_unique_bags,
    extracted_folders,
    resolve_sources,
)
from ctl_data.datasets.splits import assign_splits
from ctl_data.datasets.write import card_header, finish_dataset, write_parts
from ctl_data.errors import ConfigError, DatasetError
from ctl_data.heap import release_free_memory
from ctl_data.layout import CARD_FILE, LABEL_COLUMNS, SPLITS, VARIANCE_COLUMNS
from ctl_data.locks import output_lock
from ctl_data.pipeline_file import pipeline_from_dict
from ctl_data.tables import read_table
from ctl_data.versions import check_format

if TYPE_CHECKING:
    from ctl_data.executor import ExecutorSpec

log = logging.getLogger(__name__)


#: How long a build waits for another build that uses the same ``--work`` folder.
WORK_WAIT_S = 6 * 3600.0


def extraction_hash(pipeline: dict[str, Any]) -> str:
    """Hash of a pipeline without ``dataset`` and ``name``: what the samples depend on."""
    with contextlib.suppress(ConfigError):  # fill defaults of keys added since it was written
        pipeline = pipeline_from_dict(pipeline).to_dict()
    d = {k: v for k, v in pipeline.items() if k not in ("dataset", "name")}
    return digest(d)


class _Folder:
    """An extracted folder: its manifest and samples table."""

    def __init__(self, path: Path) -> None:
        self.path = path
        mpath = path / "manifest.json"
        try:
            self.manifest: dict[str, Any] = checked.read_json(
                mpath, "the extraction manifest", DatasetError, root=path)
        except (OSError, json.JSONDecodeError) as err:
            raise DatasetError(f"{mpath}: cannot read the extraction manifest: {err}") from err
        m = self.manifest
        check_format("manifest", m.get("format_version", "0.0"), str(mpath))
        self.bag_id = str(m.get("bag_id") or path.name)
        contacts = m.get("products", {}).get("contacts")
        if not m.get("complete") or not contacts or not (path / contacts["file"]).exists():
            raise DatasetError(_no_samples(path, m, contacts))
        self.samples_file = path / contacts["file"]
        want = contacts.get("sha256")
        if isinstance(want, str) and file_sha256(self.samples_file) != want:
            raise DatasetError(f"{self.samples_file}: its content does not match the sha256 in "
                               f"{mpath} (changed or damaged since it was written); re-extract "
                               "its bag (ctl-data extract BAG --out DIR)")
        self.stats: dict[str, Any] = dict(contacts.get("stats") or {})
        self.pipeline: dict[str, Any] = m.get("pipeline") or {}
        self.hash = extraction_hash(self.pipeline)
        self.maps: dict[str, Any] = m.get("products", {}).get("gridmaps") or {}

    def table(self) -> pa.Table:
        return read_table(self.samples_file, "samples")


def _no_samples(path: Path, m: dict[str, Any], contacts: dict[str, Any] | None) -> str:
    """Why an extraction folder has no samples for a dataset, and what to do about it."""
    bag = m.get("bag") or "its bag"
    if not m.get("complete"):
        return (f"{path}: no wheel-contact samples: its extraction is incomplete (interrupted or "
                f"failed); rerun ctl-data extract {bag} --out {path} (a rerun finishes the job)")
    if contacts:
        return (f"{path}: no wheel-contact samples: {contacts.get('file')} is missing; "
                f"re-extract: ctl-data extract {bag} --out {path}")
    skipped = m.get("skipped") or {}
    reasons: dict[str, list[str]] = {}
    for stage, reason in skipped.items():
        reasons.setdefault(str(reason), []).append(stage)
    why = "; ".join(f"{', '.join(stages)}: {r}" for r, stages in reasons.items())
    if "elevation" in skipped or "contacts" in skipped:  # no maps: a labels-only bag
        return (f"{path}: no wheel-contact samples: {bag} has traction labels only (skipped "
                f"{why}). A dataset pairs each label with the map cells under the wheels, so "
                "its bags need a point cloud or laser scan (topics.cloud): leave this bag out "
                "of the dataset, or, if it has a cloud on another topic, extract it again with "
                "--set topics.cloud=/your/cloud")
    return (f"{path}: no wheel-contact samples: the extraction ran "
            f"{', '.join(m.get('products', {})) or 'nothing'} without the contacts stage; "
            f"extract it with every stage: ctl-data extract {bag} --out {path}")


def _differing(a: dict[str, Any], b: dict[str, Any]) -> str:
    keys = sorted(k for k in set(a) | set(b) if k not in ("dataset", "name")
                  and a.get(k) != b.get(k))
    return f" (differing sections: {', '.join(keys)})" if keys else ""


def _check_pipelines(folders: list[_Folder], cfg: PipelineConfig) -> str:
    first = folders[0]
    for f in folders[1:]:
        if f.hash != first.hash:
            raise DatasetError(
                f"bags extracted with different pipelines: {first.path} (pipeline hash "
                f"{first.hash}) and {f.path} (pipeline hash {f.hash})"
                f"{_differing(first.pipeline, f.pipeline)}; re-extract them with one pipeline "
                "(give the bags, not the folders, and one --pipeline)")
    want = extraction_hash(cfg.to_dict())
    if first.hash != want:
        raise DatasetError(
            f"{first.path}: extracted with pipeline hash {first.hash}, but --pipeline gives "
            f"{want}{_differing(first.pipeline, cfg.to_dict())}; pass the pipeline it was "
            "extracted with, or give the bags to re-extract")
    return want


def _columns(table: pa.Table, path: Path) -> tuple[list[str], list[str]]:
    md = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    try:
        return json.loads(md["ctl.phi_columns"]), json.loads(md["ctl.v_columns"])
    except (KeyError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: samples without ctl.phi_columns / ctl.v_columns metadata"
                           ) from err


def _feature_stats(table: pa.Table, columns: list[str]) -> dict[str, dict[str, float | None]]:
    out: dict[str, dict[str, float | None]] = {}
    for c in columns:
        a = table.column(c).to_numpy().astype(np.float64)
        a = a[np.isfinite(a)]
        out[c] = ({"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()),
                   "max": float(a.max())} if a.size else
                  {"mean": None, "std": None, "min": None, "max": None})
    return out


def _visual(folders: list[_Folder]) -> dict[str, Any]:
    """Backbone and encoder ids from the maps products (same pipeline: same for all)."""
    feats = [f.maps.get("metadata", {}).get("features") for f in folders]
    found = [x for x in feats if x]
    if not found:
        absent = {f.maps.get("metadata", {}).get("features_absent") for f in folders} - {None}
        return {"backbone": None, "encoder": None, "random_vit": False,
                "features_absent": "; ".join(sorted(absent)) or "no visual features"}
    m = found[0]
    return {
        "backbone": {"id": m.get("backbone"), "random_init": bool(m.get("random_init")),
                     "seed": m.get("seed"), "weights": m.get("weights"),
                     "weights_sha256": m.get("weights_sha256"),
                     "precision": m.get("precision")},
        "encoder": {"path": m.get("encoder"), "sha256": m.get("encoder_sha256"),
                    "method": m.get("encoder_method"), "latent_dim": m.get("latent_dim")},
        "random_vit": m.get("backbone") == "random-vit" or bool(m.get("random_init")),
        "bags_with_features": len(found),
    }


def _sum_stats(stats: list[dict[str, Any]]) -> dict[str, int]:
    """Sum the bags' contact stats; counts first, then drop reasons in the stage's order."""
    out: dict[str, int] = {}
    for s in stats:
        for k, v in s.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out[k] = out.get(k, 0) + int(v)
    first = ["states", "snapshots", "pairs", "no_snapshot", *DROP_REASONS]
    return {k: out[k] for k in [*first, *sorted(out)] if k in out}


def _check_splits(env_cards: dict[str, Any], cfg: PipelineConfig) -> None:
    """Every split with a positive fraction must get samples in every environment: the trainer
    reads each (train, val for early stopping, test for the metrics). Refused at build time,
    saying which and why, rather than by the trainer later."""
    d = cfg.dataset
    for env, c in env_cards.items():
        empty = [s for i, s in enumerate(SPLITS) if c["samples"][s] == 0 and d.fractions[i] > 0]
        if not empty:
            continue
        total = sum(c["samples"].values())
        drops = c["drops"]
        if d.split == "block":
            blocks = ", ".join(f"{s} {c['blocks'].get(s, 0)}" for s in SPLITS)
            why = (f"the {total} samples kept fall in {sum(c['blocks'].values())} time blocks "
                   f"of dataset.block_seconds={d.block_seconds:g} s ({blocks}); "
                   f"{drops.get('split_guard', 0)} were dropped near block boundaries "
                   f"(dataset.guard_seconds={d.guard_seconds:g}) and "
                   f"{drops.get('split_snapshot', 0)} for a snapshot in another split's block")
            fix = ("give longer or more bags, lower dataset.block_seconds, or use "
                   "dataset.split=state")
        elif d.split == "bag":
            per_bag = {b["bag_id"]: b["samples"] for b in c["bags"]}
            dealt = "; ".join(f"{s}: " + ", ".join(f"{b} ({per_bag.get(b, 0)} samples)"
                                                  for b in c.get("split_bags", {}).get(s, []))
                              for s in empty)
            why = f"its drives dealt there have no samples after the drops ({dealt})"
            fix = "give longer drives or more of them"
        else:
            why = f"{total} samples are too few for dataset.fractions={list(d.fractions)}"
            fix = "give longer or more bags"
        raise DatasetError(
            f"environment {env}: split {', '.join(empty)} gets no samples (bags: "
            f"{', '.join(b['bag_id'] for b in c['bags'])}): {why}; {fix}, or set its fraction "
            "to 0 in dataset.fractions")


def in_sample_line(held: dict[str, Any]) -> str:
    """The warning of a ``random`` split: its val/test rows are in-sample."""
    parts = [f"{s} {100 * (st['identical_in_train_share'] or 0):.1f} % identical to a train "
             f"row, {100 * (st['state_in_train_share'] or 0):.1f} % of a train state, "
             f"{100 * (st['near_train_share'] or 0):.1f} % within guard_seconds of one"
             for s, st in held.items()]
    return ("dataset.split=random is IN-SAMPLE: rows are dealt one by one, so val/test rows "
            "lie among the train rows of the same drive (" + "; ".join(parts) + "); their "
            "numbers are not held out (use split=bag or block)")


def _split_rows(table: pa.Table, bag_names: list[str], phi_cols: list[str], v_cols: list[str],
                cfg: PipelineConfig, env: str) -> tuple[pa.Table, Any, dict[str, Any],
                                                        dict[str, Any]]:
    """De-duplicate (``dataset.dedupe``) and split one environment's sorted rows; check that
    val and test share nothing with train (every split but ``random``)."""
    n_in = table.num_rows
    bag_index = np.searchsorted(np.array(bag_names), table.column("bag_id").to_numpy(
        zero_copy_only=False))
    stamp = table.column("stamp").to_numpy()
    state = state_keys(bag_index, stamp)
    feats = feature_keys(table, feature_columns(phi_cols, v_cols))
    views = table.column("views").to_numpy().astype(np.int64)
    if cfg.dataset.dedupe:
        keep, views = dedupe_rows(state, feats, views)
        table, bag_index, state, feats = (table.take(pa.array(keep)), bag_index[keep],
                                          state[keep], feats[keep])
        stamp = stamp[keep]
        i = table.column_names.index("views")
        table = table.set_column(i, "views", pa.array(views.astype(np.int32)))
    res = assign_splits(bag_index, stamp, table.column("snapshot_stamp").to_numpy(),
                        cfg.dataset, env, bag_names)
    held = held_out_stats(res.split, state, feats, bag_index, stamp,
                          int(round(cfg.dataset.guard_seconds * 1e9)))
    check_held_out(env, cfg.dataset.split, held)
    rows_card = {
        "extracted": int(n_in),
        "distinct": int(table.num_rows),
        "before_dedupe": {s: int(views[res.split == i].sum()) for i, s in enumerate(SPLITS)},
        "after_dedupe": {s: int((res.split == i).sum()) for i, s in enumerate(SPLITS)},
        "states": {s: int(np.unique(state[res.split == i]).size) for i, s in enumerate(SPLITS)},
        "states_total": int(np.unique(state).size),
    }
    return table, res, held, rows_card


def _prepare_target(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / CARD_FILE).exists():
            raise DatasetError(f"{out}: exists and is not a dataset (no {CARD_FILE}); choose "
                               "another --out or remove it")
        if not overwrite:
            raise DatasetError(f"{out}: dataset exists; pass --overwrite to replace it")


def build_dataset(
    out: str | Path,
    envs: Mapping[str, Sequence[str | Path]],
    cfg: PipelineConfig,
    work: str | Path | None = None,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    executor: ExecutorSpec | None = None,
) -> dict[str, Any]:
    """Build the dataset ``out`` and return its card.

    Bags are extracted one job per bag on ``executor`` (default: the local pool of
    ``workers``); the splits, parts and card are this process's work, the card last. The
    dataset's lock (:func:`ctl_data.locks.output_lock`) is held for the build: a second build
    into the same folder is refused.

    Args:
        out: the dataset folder.
        envs: environment name -> bags, extracted folders or globs.
        cfg: the pipeline (every bag is extracted with it; an extracted folder must match it).
        work: the folder of the extractions (default: ``<out parent>/_extracted/<out name>``).
        workers: local processes, where ``executor`` is not given.
        overwrite: replace an existing dataset.
        progress: show progress bars.
        executor: where the extraction jobs run (local pool or Ray).

    Raises:
        DatasetError: an environment has no bag or no samples after the drops, a split gets
            none, the extractions disagree (pipelines, schema versions), or ``out`` holds a
            dataset and ``overwrite`` is not given.
        ConfigError: an environment name or a path pattern is not valid.
        OutputError: ``out`` is in use by another build.
        JobsFailed: some bags could not be extracted (the per-bag table).
    """
    out = Path(out)
    work_dir = Path(work) if work is not None else out.parent / "_extracted" / out.name
    # a --work shared with another build is waited for (its bags' locks would refuse ours)
    with output_lock(out, "build-dataset"), \
            output_lock(work_dir, "build-dataset --work", wait_s=WORK_WAIT_S):
        return _build_locked(out, envs, cfg, work_dir, workers, overwrite, progress, executor)


def _build_locked(out: Path, envs: Mapping[str, Sequence[str | Path]], cfg: PipelineConfig,
                  work: str | Path | None, workers: int, overwrite: bool, progress: bool,
                  executor: ExecutorSpec | None) -> dict[str, Any]:
    _prepare_target(out, overwrite)  # before any work: fail fast
    sources = resolve_sources(envs)
    given = [_Folder(s.path) for ss in sources.values() for s in ss if s.kind == "extracted"]
    if given:  # refuse mixed pipelines before extracting anything
        _check_pipelines(given, cfg)
    work_dir = Path(work) if work is not None else out.parent / "_extracted" / out.name
    paths = extracted_folders(sources, cfg, work_dir, workers=workers, progress=progress,
                              executor=executor)
    folders = {env: [_Folder(p) for p in ps] for env, ps in paths.items()}
    every = [f for fs in folders.values() for f in fs]
    check_unique_bags({e: [f.path for f in fs] for e, fs in folders.items()},
                      {f.path: f.bag_id for f in every})
    ext_hash = _check_pipelines(every, cfg)
    resolved = cfg  # same extraction sections as every folder (checked), and its dataset split
    phi_cols: list[str] | None = None
    v_cols: list[str] | None = None
    env_cards: dict[str, Any] = {}
    header = card_header(out.name, resolved)
    # one environment at a time: split, checked, written into the dataset's temporary folder
    # and let go, so that memory holds one environment's rows, not the dataset's
    with atomic_folder(out) as tmp:
        for env, fs in folders.items():
            splits, env_cards[env], phi_cols, v_cols = _environment(env, fs, every, phi_cols,
                                                                   v_cols, cfg)
            _check_splits({env: env_cards[env]}, cfg)
            write_parts(tmp, out.name, env, splits, header["pipeline_hash"], phi_cols, v_cols)
            del splits
            release_free_memory()  # what the environment's rows took goes back to the OS
        assert phi_cols is not None
        assert v_cols is not None
        card = _card(header, ext_hash, every, phi_cols, v_cols, env_cards, cfg)
        finish_dataset(tmp, out.name, card, resolved)
    return card


def _card(header: dict[str, Any], ext_hash: str, every: list[_Folder], phi_cols: list[str],
          v_cols: list[str], env_cards: dict[str, Any], cfg: PipelineConfig) -> dict[str, Any]:
    warnings: list[str] = []  # an empty split is refused; a random split is in-sample
    if cfg.dataset.split == "random":
        warnings += [f"{env}: {in_sample_line(c['held_out'])}" for env, c in env_cards.items()]
    first_md = every[0].manifest
    contact_md = {k.decode(): v.decode() for k, v in
                  (read_table(every[0].samples_file, "samples").schema.metadata or {}).items()}
    card: dict[str, Any] = {
        **header,
        "extraction_hash": ext_hash,
        "extracted_by_ctl": first_md.get("ctl_version"),
        "phi_columns": phi_cols,
        "v_columns": v_cols,
        "label_columns": LABEL_COLUMNS,
        "variance_columns": VARIANCE_COLUMNS,
        "layers": json.loads(contact_md.get("ctl.layers", "[]")),
        "wheels": json.loads(contact_md.get("ctl.wheels", "[]")),
        "frame": contact_md.get("ctl.frame"),
        "label": contact_md.get("ctl.label"),
        "association": json.loads(contact_md.get("ctl.association", "{}")),
        "split": cfg.dataset.model_dump(mode="json"),
        "in_sample": cfg.dataset.split == "random",
        **_visual(every),
        "envs": env_cards,
        "warnings": warnings,
    }
    return card


def _environment(env: str, fs: list[_Folder], every: list[_Folder], phi_cols: list[str] | None,
                 v_cols: list[str] | None, cfg: PipelineConfig
                 ) -> tuple[dict[str, pa.Table], dict[str, Any], list[str], list[str]]:
    """One environment's rows, sorted, de-duplicated and split: the split tables, its card
    entry, and the feature columns (checked against the other environments' so far)."""
    parts = []
    for f in fs:
        t = f.table()
        p, v = _columns(t, f.samples_file)
        if phi_cols is None:
            phi_cols, v_cols = p, v
        elif (p, v) != (phi_cols, v_cols):
            raise DatasetError(f"{f.samples_file}: feature columns differ from "
                               f"{every[0].samples_file}")
        if "views" not in t.column_names:  # samples schema 1.0: one view per row
            t = t.append_column("views", pa.array(np.ones(t.num_rows, np.int32)))
        parts.append(t.replace_schema_metadata(None))
    # one column order and type for every part: an older extraction's (samples 1.0) views
    # column was appended last and is nullable
    first = parts[0].schema
    table = pa.concat_tables([pt.select(first.names).cast(first) for pt in parts])
    del parts
    drops = _sum_stats([f.stats for f in fs])
    if table.num_rows == 0:
        reasons = ", ".join(f"{k}={v}" for k, v in drops.items() if k not in
                            ("samples", "states_with_samples"))
        raise DatasetError(f"environment {env}: 0 samples after drops (bags: "
                           f"{', '.join(f.bag_id for f in fs)}; {reasons})")
    idx = pc.sort_indices(table, [("bag_id", "ascending"), ("stamp", "ascending"),
                                  ("snapshot_stamp", "ascending")])
    table = table.take(idx)
    assert phi_cols is not None
    assert v_cols is not None
    bag_names = sorted({f.bag_id for f in fs})
    table, res, held, rows_card = _split_rows(table, bag_names, phi_cols, v_cols, cfg, env)
    splits = {s: table.filter(pa.array(res.split == i)) for i, s in enumerate(SPLITS)}
    counts = {s: int((res.split == i).sum()) for i, s in enumerate(SPLITS)}
    stat_cols = phi_cols + v_cols + LABEL_COLUMNS + VARIANCE_COLUMNS
    kept = table.select(stat_cols).filter(pa.array(res.split >= 0))
    card = {
        "bags": [{"bag_id": f.bag_id, "bag": f.manifest.get("bag"), "extracted": str(f.path),
                  "fingerprint": f.manifest.get("fingerprint"),
                  "samples": int(pc.sum(pc.equal(table.column("bag_id"), f.bag_id)).as_py()
                                 or 0)} for f in fs],
        "samples": counts,
        "samples_total": int(kept.num_rows),
        "rows": rows_card,
        "held_out": held,
        "drops": {**drops, **res.drops},
        "blocks": res.blocks if cfg.dataset.split == "block" else {},
        **({"split_bags": res.bags} if cfg.dataset.split == "bag" else {}),
        "features": _feature_stats(kept, stat_cols),
    }
    log.info(f"{env}: {kept.num_rows} samples (" + ", ".join(f"{s} {n}" for s, n in
                                                      counts.items()) + ")"
             + (f"; {rows_card['extracted']} rows before de-duplication"
                if cfg.dataset.dedupe else ""))
    if cfg.dataset.split == "random":
        log.warning(f"{env}: {in_sample_line(held)}")
    return splits, card, phi_cols, v_cols
