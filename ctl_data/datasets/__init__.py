"""Datasets: wheel-contact samples of several environments -> Hive-partitioned Parquet with a card.

- :mod:`~ctl_data.datasets.inputs`: ``NAME=PATHS`` arguments / YAML, globs, extraction of bags.
- :mod:`~ctl_data.datasets.dedupe`: a state's identical rows collapsed (``views``), and what
  val/test share with train (checked at build time).
- :mod:`~ctl_data.datasets.splits`: train/val/test, ``block`` (default), ``bag``, ``state`` or
  ``random`` (the paper's, in-sample).
- :mod:`~ctl_data.datasets.build`: :func:`build_dataset` (refuses to overwrite unless asked).
- :mod:`~ctl_data.datasets.write`: :func:`write_dataset`, the one writer (atomic, card last).
- :mod:`~ctl_data.datasets.read`: :func:`open_dataset`, :func:`load_split` (version checks), the
  one reader (the trainer's is built on it).
- :mod:`~ctl_data.datasets.synthetic`: :func:`make_synthetic_dataset` for tests and benchmarks.

The names of the layout (splits, side files, columns) are in :mod:`ctl_data.layout`.
"""

from ctl_data.datasets.build import build_dataset
from ctl_data.datasets.inputs import load_envs_yaml, merge_envs, parse_env_args
from ctl_data.datasets.read import Dataset, load_split, open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.datasets.write import write_dataset

__all__ = ["Dataset", "build_dataset", "load_envs_yaml", "load_split", "make_synthetic_dataset",
           "merge_envs", "open_dataset", "parse_env_args", "write_dataset"]
