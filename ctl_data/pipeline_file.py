"""A pipeline file: found by path or by name (a local ``pipelines/NAME.yaml``, else a shipped
pipeline), read as YAML, ``--set`` overrides applied, validated as a
:class:`~ctl_data.config.PipelineConfig`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.overrides import apply_overrides, validate
from ctl_data.package_data import PIPELINES_DIR, Traversable
from ctl_data.yamlio import read_yaml


def shipped_pipelines() -> list[str]:
    """Names of the pipelines shipped with ctl (``sim``, ``jackal``)."""
    return sorted(f.name[:-5] for f in PIPELINES_DIR.iterdir() if f.name.endswith(".yaml"))


def resolve_pipeline_path(path: str | Path | None) -> Path | Traversable:
    """A pipeline file as given, or one by name (default ``sim``): ``NAME`` is
    ``./pipelines/NAME.yaml`` where that file exists (where ``ctl-data init-pipeline --out
    pipelines/NAME.yaml`` writes), else the shipped ``NAME``.

    Raises:
        ConfigError: no such file, local pipeline or shipped pipeline.
    """
    if path is None:
        return PIPELINES_DIR / "sim.yaml"
    p = Path(path)
    if p.exists():
        return p
    names = shipped_pipelines()
    local = Path("pipelines") / f"{path}.yaml"
    if p.name == str(path) and p.suffix != ".yaml" and local.is_file():
        return local
    if str(path) in names:
        return PIPELINES_DIR / f"{path}.yaml"
    raise ConfigError(f"pipeline {str(path)!r} not found (neither a file, nor "
                      f"pipelines/{p.name}.yaml here, nor a shipped pipeline: "
                      f"{', '.join(names)})")


def load_pipeline(
    path: str | Path | None = None, overrides: Sequence[str] | dict[str, Any] = ()
) -> PipelineConfig:
    """Load and validate a pipeline YAML, applying ``--set`` overrides first.

    Args:
        path: a file, or a pipeline's name (see :func:`resolve_pipeline_path`); None: ``sim``.
        overrides: ``dotted.key=value`` strings, or a dict of them.

    Raises:
        ConfigError: the file is missing or not YAML, a key is unknown, or a value is out of
            its range (the message names the key).
    """
    p = resolve_pipeline_path(path)
    data = read_yaml(p, f"pipeline {p}") or {}
    if not isinstance(data, dict):
        raise ConfigError(f"pipeline {p}: top level must be a mapping")
    return pipeline_from_dict(data, overrides, source=str(p))


def pipeline_from_dict(
    data: dict[str, Any],
    overrides: Sequence[str] | dict[str, Any] = (),
    source: str = "pipeline",
) -> PipelineConfig:
    """Validate a pipeline given as a dict (e.g. the copy stored beside a dataset)."""
    try:  # deep copy, plain types (a loaded YAML is bounded: ctl_data.yamlio)
        data = json.loads(json.dumps(data, allow_nan=True))
    except (TypeError, ValueError, RecursionError) as err:
        raise ConfigError(f"{source}: not plain JSON data: {err}") from err
    apply_overrides(data, overrides, PipelineConfig)
    return validate(PipelineConfig, data, source)
