"""Names shared by the samples schema, the dataset layout and the trainer, in one place.

- Columns of a samples row (``schemas/samples.json``): ``phi_<wheel>_<layer>`` for the layers read
  under each wheel (wheel-major), the state inputs ``v`` by their ``contacts.state_inputs`` names
  (``vx``, ``wz``, ``v_cmd``, ``w_cmd``), the labels ``xi_x``, ``xi_z`` and their variances.
- A dataset folder: ``env=<name>/split=<train|val|test>/part-0.parquet`` (Hive partitions) and
  the side files ``_card.json`` (written last: the dataset is complete) and ``_pipeline.yaml``.
"""

from __future__ import annotations

from pathlib import Path

#: Wheel order of every per-wheel column: front-left, front-right, rear-left, rear-right.
WHEELS = ("fl", "fr", "rl", "rr")
LABEL_COLUMNS = ["xi_x", "xi_z"]
VARIANCE_COLUMNS = ["xi_x_var", "xi_z_var"]
SPLITS = ("train", "val", "test")
#: Which robot limits (``robot.v_limits`` / ``robot.w_limits``) bound each state input column.
STATE_INPUT_LIMITS = {"vx": "v_limits", "v_cmd": "v_limits", "wz": "w_limits",
                      "w_cmd": "w_limits"}

CARD_FILE = "_card.json"
CARD_FORMAT = "ctl-dataset"
PIPELINE_FILE = "_pipeline.yaml"
#: The side files (card, pipeline) start with ``_``, so Hive-aware readers skip them (Hadoop's
#: ``_SUCCESS``).
IGNORE_PREFIXES = [".", "_"]
PART_FILE = "part-0.parquet"


#: A layer named ``<base>_rel`` (in ``contacts.layers``, so in phi) is derived, not a map layer:
#: under each wheel the map layer ``<base>`` less the mean of its values under the four wheels
#: (all read in the same snapshot). ``elevation_rel`` is each wheel's height relative to the
#: robot's footprint: front minus rear is the slope along the heading, left minus right the roll,
#: and neither moves with the map's height datum (docs/method.md section 3).
RELATIVE_SUFFIX = "_rel"


def layer_base(layer: str) -> str:
    """The map layer a phi layer reads: ``<base>`` for ``<base>_rel``, else the layer itself."""
    if layer.endswith(RELATIVE_SUFFIX) and len(layer) > len(RELATIVE_SUFFIX):
        return layer[: -len(RELATIVE_SUFFIX)]
    return layer


def is_relative(layer: str) -> bool:
    """Whether a phi layer is relative to the four wheels' mean (:data:`RELATIVE_SUFFIX`)."""
    return layer_base(layer) != layer


def map_layers(layers: list[str]) -> list[str]:
    """The map layers phi layers read, in first-use order, without repeats."""
    return list(dict.fromkeys(layer_base(layer) for layer in layers))


def phi_columns(layers: list[str]) -> list[str]:
    """``phi_<wheel>_<layer>``, wheel-major (all layers of FL, then FR, RL, RR)."""
    return [f"phi_{w}_{layer}" for w in WHEELS for layer in layers]


def partition_dir(root: str | Path, env: str, split: str) -> Path:
    """The folder of one environment's split in a dataset."""
    return Path(root) / f"env={env}" / f"split={split}"
