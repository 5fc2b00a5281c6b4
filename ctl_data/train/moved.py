"""A run whose dataset has moved: ``continual --resume --data NEW`` and navigate's dataset.

A run's ``config.json`` and its stages' ``meta.json`` name the dataset by the absolute path it
had when the run started. A project folder copied to another machine, or a dataset moved,
leaves that path stale. The run is then still the same run on the same data if every
environment of the dataset that a finished stage trained on has the Parquet fingerprint that
stage recorded (``meta.json`` ``dataset.fingerprint``, :func:`ctl_data.train.data.env_fingerprint`):
that is what is checked here, and nothing weaker. A stale path with no finished stage to
compare is not taken as a move (nothing says it is the same dataset).
"""

from __future__ import annotations

from pathlib import Path

from ctl_data.errors import CheckpointError
from ctl_data.train.checkpoints import read_run_json
from ctl_data.train.data import env_fingerprint


def recorded_fingerprints(run_dir: Path) -> dict[str, set[str]]:
    """Per environment, the dataset fingerprints the run's finished stages recorded."""
    out: dict[str, set[str]] = {}
    for meta_path in sorted(run_dir.glob("*/seed-*/stage-*/meta.json")):
        try:
            meta = read_run_json(meta_path, "a stage's meta.json")
        except CheckpointError:
            continue  # a damaged stage is reported where it is loaded, not here
        ds = meta.get("dataset")
        if isinstance(ds, dict) and isinstance(ds.get("env"), str) \
                and isinstance(ds.get("fingerprint"), str):
            out.setdefault(ds["env"], set()).add(ds["fingerprint"])
    return out


def same_data_moved(old: str, new: str, run_dir: Path) -> str | None:
    """Why the run's dataset ``old`` (its recorded path, no longer a dataset) may be taken as
    ``new``; None where it may not (``old`` still exists, no finished stage to compare, or a
    fingerprint differs)."""
    if (Path(old) / "_card.json").exists() or not (Path(new) / "_card.json").exists():
        return None
    recorded = recorded_fingerprints(run_dir)
    if not recorded:
        return None
    for env, prints in sorted(recorded.items()):
        if not (Path(new) / f"env={env}").is_dir() or prints != {env_fingerprint(new, env)}:
            return None
    return (f"the run's dataset {old} is not there; {new} has the same Parquet fingerprints "
            f"for {', '.join(sorted(recorded))} (the finished stages'), so the run continues "
            "on it")


def run_dataset(stage_folder: Path, recorded: str, env: str, fingerprint: str | None
                ) -> Path | None:
    """A stage's dataset where its ``meta.json`` path is stale: the run's ``config.json``
    ``data`` (rewritten by a resume on the moved dataset), if that dataset has ``env`` with the
    stage's ``fingerprint``; else None."""
    cfg_path = Path(stage_folder).parent.parent.parent / "config.json"
    if (Path(recorded) / "_card.json").exists() or not cfg_path.exists() or not fingerprint:
        return None
    try:
        data = read_run_json(cfg_path, "the run's config").get("data")
    except CheckpointError:
        return None
    if not isinstance(data, str) or not (Path(data) / f"env={env}").is_dir():
        return None
    return Path(data) if env_fingerprint(data, env) == fingerprint else None
