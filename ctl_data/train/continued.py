"""The numbers of a ``--from`` run's earlier stages: taken from the run it continues.

A run started with ``--from runs/ID/METHOD/seed-S/stage-I-NAME`` trains stages I+1.. on its own
dataset, which may hold only the new environments (a new site). Its metrics span every stage
from 1: the earlier stages' columns (n_kj, coverage and variances, R's numbers, the first stage's
calibration) come from that run's ``metrics.json`` where it is there and covers those stages,
else only their test NLLs, as their ``meta.json`` recorded them when they were trained. The new
stages are scored here, on each environment the dataset has a test split of; the others are
left empty (forgetting on them needs their test splits in the dataset). ``metrics.json`` says
which is which under ``continued`` (:func:`continued_info`) and the report marks the columns.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ctl_data.errors import CtlError, DatasetError
from ctl_data.train.checkpoints import read_run_json, run_of
from ctl_data.versions import check_format

log = logging.getLogger(__name__)

#: Per-stage matrices (rows: test env k, columns: stage j) copied from the earlier run.
MATRIX_KEYS = ("nll", "coverage95", "s2_epi_median", "s2_ale_median")


def earlier_metrics(cfg: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """The continued run's ``metrics.json`` where it is there and its first environments are
    this run's earlier ones, with a note saying where the earlier numbers come from."""
    prior = list(cfg["prior_envs"])
    run = run_of(Path(cfg["from"]))
    path = run / "metrics.json"
    fallback = ("their test NLL as each stage's meta.json recorded it; coverage and variances "
                "are not there")
    if not path.exists():
        return None, f"{run.name}/metrics.json is not there: {fallback}"
    try:
        metrics = read_run_json(path, "a run's metrics.json", DatasetError)
        check_format("metrics", metrics.get("format_version", "1.0"), str(path))
        if not isinstance(metrics.get("envs"), list) or not isinstance(metrics.get("methods"),
                                                                        dict):
            raise DatasetError(f"{path}: not a run's metrics.json (no envs list and methods "
                               "mapping)")
    except CtlError as err:
        log.warning(f"--from: the continued run's numbers are not used: {err}")
        return None, f"{run.name}/metrics.json cannot be read: {fallback}"
    if list(metrics["envs"][:len(prior)]) != prior:
        return None, (f"{run.name}/metrics.json covers {', '.join(metrics['envs'])}, not the "
                      f"stages {', '.join(prior)}: {fallback}")
    return metrics, f"{run.name}/metrics.json, the run it continues"


def merge_earlier(entry: dict[str, Any], earlier: dict[str, Any] | None, stages: int,
                  series: tuple[str, ...]) -> None:
    """Put the earlier run's per-seed numbers of its first ``stages`` stages into ``entry``
    (one seed of :func:`ctl_data.train.metrics.diagnose_lineage`): the matrices'
    (:data:`MATRIX_KEYS`) columns, the per-stage ``series`` and the first stage's calibration.
    Forgetting is the caller's to recompute."""
    if earlier is not None:
        for key in MATRIX_KEYS:
            old = earlier.get(key) or []
            for k in range(min(stages, len(old))):
                for j in range(k, min(stages, len(old[k]))):
                    entry[key][k][j] = old[k][j]
        for key in series:
            old = earlier.get(key) or []
            for j in range(min(stages, len(old))):
                entry[key][j] = old[j]
        entry["first_stage"] = earlier.get("first_stage") or {}


def earlier_seed(metrics: dict[str, Any] | None, method: str, seed: str
                 ) -> dict[str, Any] | None:
    """One seed's entry of the earlier run's metrics (None where it lacks the method or seed)."""
    if metrics is None:
        return None
    return metrics["methods"].get(method, {}).get("seeds", {}).get(seed)


def continued_info(cfg: dict[str, Any], envs: list[str], card_envs: set[str], source: str
                   ) -> dict[str, Any]:
    """``metrics.json``'s ``continued``: which stages came from the earlier run (and from
    which file), which are new, and on which environments the new ones were scored."""
    prior = len(cfg["prior_envs"])
    seen = list(dict.fromkeys(envs))
    return {"run": run_of(Path(cfg["from"])).name, "earlier_stages": prior,
            "earlier_source": source, "new_stages": list(range(prior + 1, len(envs) + 1)),
            "scored_envs": [e for e in seen if e in card_envs],
            "not_scored_envs": [e for e in seen if e not in card_envs]}


def report_lines(metrics: dict[str, Any]) -> list[str]:
    """The report's paragraph on a continued run (nothing for a run from stage 1)."""
    info = metrics.get("continued")
    if not info:
        return []
    envs, n = metrics["envs"], info["earlier_stages"]
    lines = [f"This run continues run `{info['run']}` after its stage {n} ({envs[n - 1]}). "
             f"Stages 1-{n} ({', '.join(envs[:n])}) are not new: their numbers, marked "
             f"\"(earlier)\" in the tables, come from {info['earlier_source']}. "
             f"{_stages(info['new_stages'])} ({', '.join(envs[n:])}) "
             f"{'is' if len(info['new_stages']) == 1 else 'are'} new: trained and scored in "
             f"this run on the test splits of {', '.join(info['scored_envs']) or 'none'}."]
    if info["not_scored_envs"]:
        lines.append(f"The dataset has no data of {', '.join(info['not_scored_envs'])}, so the "
                     "new stages are not scored there and forgetting on them after the new "
                     "stages is not measured: give a dataset that also holds their test splits "
                     "to measure it.")
    return [" ".join(lines), ""]


def _stages(numbers: list[int]) -> str:
    if len(numbers) == 1:
        return f"Stage {numbers[0]}"
    return f"Stages {numbers[0]}-{numbers[-1]}"


def stage_label(metrics: dict[str, Any], j: int, text: str) -> str:
    """``text``, a column of stage j (0-based), marked "(earlier)" where that stage's numbers
    come from the continued run."""
    info = metrics.get("continued")
    return f"{text} (earlier)" if info and j < info["earlier_stages"] else text
