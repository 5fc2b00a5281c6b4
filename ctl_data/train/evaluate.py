"""Using finished checkpoints: NLL per environment, predictions for a samples file, and
comparing two runs side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data.atomic import atomic_path
from ctl_data.datasets import open_dataset
from ctl_data.errors import CheckpointError, DatasetError, OutputError
from ctl_data.train.checkpoints import load_stage, read_run_json
from ctl_data.train.data import load_samples, load_training_split
from ctl_data.train.ensemble import predict
from ctl_data.train.metrics import mean_std, test_nll
from ctl_data.versions import check_format


def evaluate_checkpoint(checkpoint: str | Path, data_dir: str | Path, envs: list[str],
                        split: str = "test") -> dict[str, float]:
    """Ensemble NLL (stage-1 z-scored targets) of a checkpoint on each environment's split.

    Args:
        checkpoint: a stage checkpoint folder.
        data_dir: a dataset folder with the columns the checkpoint was trained on.
        envs: the environments to evaluate on.
        split: ``train``, ``val`` or ``test``.

    Returns:
        The NLL by environment.

    Raises:
        CheckpointError: the checkpoint cannot be read (:func:`load_stage`) or was trained on
            other columns than the dataset has.
        DatasetError: the dataset cannot be read, lacks an environment of ``envs``, or a split
            is empty or has NaN.
    """
    ck = load_stage(checkpoint)
    card = open_dataset(data_dir)
    card.check_envs(envs)
    v_cols = list(ck.columns["v_columns"])
    diffs = [k for k, v in card.columns.items() if k != "v_columns" and ck.columns.get(k) != v]
    diffs += [f"v_columns ({c} missing)" for c in v_cols if c not in card.v_columns]
    if diffs:
        raise CheckpointError(f"{checkpoint}: trained on other columns than {card.card_path} "
                              f"({', '.join(diffs)} differ)")
    out = {}
    for env in envs:
        # the checkpoint's inputs and label timing, whatever else the dataset holds
        s = load_training_split(data_dir, env, split, card, v_cols, ck.config.label_timing)
        out[env] = test_nll(ck.ensemble, ck.norm, s.x, s.y)
    return out


def predict_file(checkpoint: str | Path, samples: str | Path, out: str | Path) -> Path:
    """Append mu_<o>, s2_ale_<o>, s2_epi_<o> (label units, de-normalised) for each label column
    (xi_x -> x) to the samples table and write it atomically to ``out``.

    Args:
        checkpoint: a stage checkpoint folder.
        samples: a Parquet file with the checkpoint's phi and v columns.
        out: the Parquet file to write (replaced if it exists).

    Returns:
        ``out``.

    Raises:
        OutputError: ``out`` is a folder.
        CheckpointError: the checkpoint cannot be read (:func:`load_stage`).
        DatasetError: ``samples`` is missing, not Parquet, lacks a column or has NaN in one.
    """
    if Path(out).is_dir():
        raise OutputError(f"--out {out}: is a folder; give the Parquet file to write")
    ck = load_stage(checkpoint)
    cols = ck.columns
    table = load_samples(samples, cols["phi_columns"], cols["v_columns"])
    x = np.stack([table.column(c).to_numpy(zero_copy_only=False).astype(np.float32)
                  for c in cols["phi_columns"] + cols["v_columns"]], axis=1)
    ck.ensemble.eval()
    mom = predict(ck.ensemble, ck.norm.x(x))
    scale, shift = ck.norm.y_std, ck.norm.y_mean
    for i, label in enumerate(cols["label_columns"]):
        suffix = label.removeprefix("xi_")
        for name, arr in ((f"mu_{suffix}", mom.mu[:, i].numpy() * scale[i] + shift[i]),
                          (f"s2_ale_{suffix}", mom.s2_ale[:, i].numpy() * scale[i] ** 2),
                          (f"s2_epi_{suffix}", mom.s2_epi[:, i].numpy() * scale[i] ** 2)):
            if name in table.column_names:
                table = table.drop_columns([name])
            table = table.append_column(name, pa.array(arr.astype(np.float32)))
    dest = Path(out)
    with atomic_path(dest) as tmp:
        pq.write_table(table, tmp)
    return dest


def _load_metrics(run: Path) -> dict:
    path = run / "metrics.json"
    if not path.exists():
        raise DatasetError(f"{run}: no metrics.json (not a finished run)")
    return read_metrics(path)


def read_metrics(path: Path) -> dict:
    """A run's ``metrics.json``: readable, an object with ``envs`` and ``methods``, and of this
    ctl's format version (an unversioned file is 1.0)."""
    m = read_run_json(path, "a run's metrics.json", DatasetError)
    if not isinstance(m.get("envs"), list) or not isinstance(m.get("methods"), dict):
        raise DatasetError(f"{path}: not a run's metrics.json (no envs list and methods "
                           "mapping)")
    check_format("metrics", m.get("format_version", "1.0"), str(path))
    return m


def compare_runs(run_a: str | Path, run_b: str | Path) -> list[str]:
    """Lines of a side-by-side table: per method, mean adaptation n_jj and mean forgetting on
    each earlier environment after the last stage, for both runs.

    Args:
        run_a: the first run folder.
        run_b: the second run folder.

    Raises:
        DatasetError: a run has no ``metrics.json``, or one that is unreadable, of another
            format version or not of the shape ctl writes.
    """
    a, b = _load_metrics(Path(run_a)), _load_metrics(Path(run_b))

    def summary(m: dict, method: str) -> tuple[str, str]:
        if method not in m["methods"]:
            return "–", "–"
        seeds = m["methods"][method]["seeds"].values()
        n = len(m["envs"])
        adapt = [np.mean([s["nll"][j][j] for j in range(n) if s["nll"][j][j] is not None])
                 for s in seeds]
        fm = [np.mean([s["fm"][k][n - 1] for k in range(n - 1) if s["fm"][k][n - 1] is not None])
              if n > 1 else None for s in seeds]

        def fmt(vals: list) -> str:
            mu, sd, _ = mean_std([float(v) for v in vals if v is not None and np.isfinite(v)])
            return "–" if mu is None else f"{mu:.2f} ± {sd:.2f}"
        return fmt(adapt), fmt(fm)

    def checked(m: dict, run: str | Path, method: str) -> tuple[str, str]:
        try:
            return summary(m, method)
        except (KeyError, TypeError, IndexError, ValueError, AttributeError) as err:
            raise DatasetError(f"{Path(run) / 'metrics.json'}: method {method}: not the shape "
                               f"ctl writes ({type(err).__name__}: {err})") from None

    names = list(dict.fromkeys(list(a["methods"]) + list(b["methods"])))
    head = (f"{'method':<10} {'A adapt n_jj':>15} {'B adapt n_jj':>15} {'A FM last':>15} "
            f"{'B FM last':>15}")
    lines = [f"A: {run_a} ({', '.join(a['envs'])})", f"B: {run_b} ({', '.join(b['envs'])})",
             head, "-" * len(head)]
    for name in names:
        (aa, af), (ba, bf) = checked(a, run_a, name), checked(b, run_b, name)
        lines.append(f"{name:<10} {aa:>15} {ba:>15} {af:>15} {bf:>15}")
    return lines
