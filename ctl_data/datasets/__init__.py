"""Datasets: wheel-contact samples of several environments -> Hive-partitioned Parquet with a card.

- :mod:`~ctl_data.datasets.inputs`: ``NAME=PATHS`` arguments / YAML, globs, extraction of bags.
- :mod:`~ctl_data.datasets.splits`: train/val/test, ``block`` (default) or ``random``.
- :mod:`~ctl_data.datasets.build`: :func:`build_dataset` (atomic, card last).
- :mod:`~ctl_data.datasets.read`: :func:`open_dataset`, :func:`load_split` (version checks).
"""

from ctl_data.datasets.build import build_dataset
from ctl_data.datasets.inputs import load_envs_yaml, merge_envs, parse_env_args
from ctl_data.datasets.read import Dataset, load_split, open_dataset

__all__ = ["Dataset", "build_dataset", "load_envs_yaml", "load_split", "merge_envs",
           "open_dataset", "parse_env_args"]
