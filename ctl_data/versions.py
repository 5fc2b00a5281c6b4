"""One version check for every file ``ctl`` reads back: schemas, extraction manifests, dataset
cards, encoders, checkpoints.

A version is ``MAJOR.MINOR``. Another major version is refused with a message that names the file
and what to do; another minor version is read with a warning (minor changes only add). The
current versions are in :data:`FORMATS`, except a Parquet schema's, which is the ``version`` of
its ``schemas/<name>.json``.

On disk the versions keep the form they were first written in: schemas, manifests and cards write
strings (``"1.0"``), encoders and checkpoints an integer major (``1``, read as ``1.0``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

from ctl_data.arrow_schemas import schema_version
from ctl_data.errors import CheckpointError, CtlError, DatasetError, SchemaError


@dataclass(frozen=True)
class Format:
    """A versioned file kind: its name in messages, current version, error and fix."""

    label: str
    current: str | int  # as written on disk
    error: type[CtlError]
    fix: str


FORMATS: dict[str, Format] = {
    # an extracted folder's manifest.json "format_version"; 1.0: first version (none before)
    "manifest": Format("extraction manifest format", "1.0", DatasetError,
                       "re-extract its bag with this version (give build-dataset the bag, or "
                       "ctl-data extract BAG --out DIR)"),
    # _card.json "format_version"; 1.0: first version; 1.1: per environment "rows" (before
    # and after de-duplication), "held_out" (what val/test share with train), "split_bags";
    # "in_sample" (a random split)
    "dataset": Format("dataset format", "1.1", DatasetError,
                      "rebuild it with this version (ctl-data build-dataset ... --overwrite)"),
    # encoder.json "format_version"; 1: first version
    "encoder": Format("encoder format", 1, CheckpointError,
                      "retrain the encoder with this version (ctl-train encoder ...)"),
    # a run's metrics.json "format_version"; 1.0: n and f per seed (written without a version);
    # 2.0: the version, calibration and R's numbers per stage, statistics over seeds, paired
    # differences (ctl_data.train.metrics)
    "metrics": Format("run metrics format", "2.0", DatasetError,
                      "rewrite it with this version: ctl-train continual with the run's --run-id, "
                      "--resume and its other options (finished stages are kept)"),
    # stage meta.json "meta_version"; 1: first version; 2: "files" (sha256 of each tensor
    # file, checked on load) and a validated schema (issue 28, same version: "parent" relative
    # to the run folder, absolute ones still read, and "envs_seen")
    "checkpoint": Format("checkpoint format", 2, CheckpointError,
                         "retrain with this version of ctl (ctl-train continual ...)"),
    # nav.json "format_version" (ctl-train navigate); 1.0: first version; 1.1: mean_r (the
    # relative variance of the cost) per trial and method; 1.2: Table IV over seeds (table,
    # comparisons, ranking; a method's group), the cost's variance unit in the config
    "nav": Format("navigation results format", "1.2", SchemaError,
                  "rerun ctl-train navigate with this version"),
}

#: Fix for a Parquet file of an unknown schema version.
SCHEMA_FIX = "re-run the command that wrote it with this version of ctl"


def _parse(version: object) -> tuple[int, int] | None:
    major, _, minor = str(version).partition(".")
    try:
        return int(major), int(minor or 0)
    except ValueError:
        return None


def current_version(kind: str) -> str:
    """The version this ``ctl`` writes of ``kind`` (a key of :data:`FORMATS` or a schema)."""
    if kind in FORMATS:
        return str(FORMATS[kind].current)
    return schema_version(kind)  # a schema's: the version of its schemas/<name>.json


def check_format(kind: str, found: object, where: str, fix: str | None = None,
                 error: type[CtlError] | None = None) -> None:
    """Refuse another major version of ``kind`` than this ctl's, warn on another minor one.

    ``kind`` is a key of :data:`FORMATS` or a schema name (``samples``, ...); ``found`` the
    version read from ``where`` (a str or an int); ``fix`` and ``error`` replace the kind's
    default advice and error class (e.g. a dataset's samples schema: rebuild the dataset)."""
    fmt = FORMATS.get(kind)
    label = fmt.label if fmt else f"{kind} schema"
    want = current_version(kind)
    err = error or (fmt.error if fmt else SchemaError)
    advice = fix or (fmt.fix if fmt else SCHEMA_FIX)
    have, need = _parse(found), _parse(want)
    if have is None or need is None or have[0] != need[0]:
        raise err(f"{where}: written with {label} v{found}, this ctl reads v{want}; {advice}")
    if have[1] != need[1]:
        warnings.warn(f"{where}: {label} v{found} differs from v{want} (minor)", stacklevel=3)
