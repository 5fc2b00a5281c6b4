"""``ctl-data init-pipeline``: a first pipeline for a robot, read off one of its bags.

Three steps, each its own module:

- :mod:`~ctl_data.init_pipeline.survey`: :func:`survey_bag` reads what a bag says about itself:
  topics, types, counts and rates; the frame of the first odometry, cloud, image and
  camera-info message; the tf tree (parent/child pairs of ``/tf_static`` and ``/tf``, with each
  edge's first transform); and the forward speeds and yaw rates of every velocity source
  (Twist, TwistStamped, Odometry).
- :mod:`~ctl_data.init_pipeline.decide`: :func:`draft_pipeline` (pure) decides the topics,
  frames and limits, by message type first and then by topic name, and lists what it could not
  decide with the key to set; it uses the tf-tree geometry of
  :mod:`~ctl_data.init_pipeline.tf_tree` and the twist-frame test of
  :mod:`~ctl_data.init_pipeline.twist`.
- :mod:`~ctl_data.init_pipeline.rendering`: :func:`render` writes the draft as a commented YAML
  pipeline.

:func:`init_pipeline` (here, what the command line calls) runs the three, checks the text with
the pipeline loader and writes it, never over an existing file.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from ctl_data.atomic import atomic_write_text
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.init_pipeline.decide import Draft, Note, Pick, draft_pipeline
from ctl_data.init_pipeline.drive import measure_bag_drive
from ctl_data.init_pipeline.rendering import render
from ctl_data.init_pipeline.survey import Edge, Survey, TopicFacts, read_window_s, survey_bag
from ctl_data.init_pipeline.tf_tree import wheel_offsets_from_tf
from ctl_data.init_pipeline.twist import TwistFrame, twist_frame
from ctl_data.pipeline_file import pipeline_from_dict

__all__ = [
    "Draft",
    "Edge",
    "Note",
    "Pick",
    "Survey",
    "TopicFacts",
    "TwistFrame",
    "draft_pipeline",
    "draft_text",
    "init_pipeline",
    "pipeline_for_bag",
    "read_window_s",
    "render",
    "survey_bag",
    "twist_frame",
    "wheel_offsets_from_tf",
]

log = logging.getLogger(__name__)


def _check(text: str, where: str) -> PipelineConfig:
    data = yaml.safe_load(text)
    if not isinstance(data, dict):  # pragma: no cover - render writes a mapping
        raise ConfigError(f"{where}: init-pipeline wrote no mapping")
    return pipeline_from_dict(data, source=where)


def draft_text(bag: str | Path, name: str, where: str) -> tuple[Draft, str]:
    """The draft of ``bag``'s pipeline and its YAML text, checked by the loader (``where``
    names it in errors): topics and frames from the survey, then the drive measured on the
    bag's odometry and commands with those topics (:mod:`~ctl_data.init_pipeline.drive`)."""
    s = survey_bag(bag)
    d = draft_pipeline(s, name)
    text = render(d, s)
    cfg = _check(text, where)
    if d.topic("cmd") is not None and d.topic("odom") is not None \
            and cfg.traction.measured_motion == "odom":
        d.drive = measure_bag_drive(bag, cfg)
        if d.drive is not None:
            text = render(d, s)
            _check(text, where)
    return d, text


def pipeline_for_bag(bag: str | Path, overrides: Sequence[str] | dict[str, Any] = ()
                     ) -> tuple[PipelineConfig, str | None, str]:
    """The pipeline ``ctl-data extract BAG`` uses with no ``--pipeline``: ``sim`` for a bag
    ``ctl-data simulate`` wrote (its MCAP metadata, :func:`ctl_data.bags.origin.simulated`),
    else the one ``init-pipeline`` would write for it (in memory). Returns the config (with
    ``overrides``), the YAML text (None for ``sim``) and what was chosen, in one line."""
    from ctl_data.bags.origin import simulated
    from ctl_data.pipeline_file import load_pipeline

    sim = simulated(bag)
    if sim is not None:
        what = ", ".join(f"{k} {v}" for k, v in sim.items())
        return (load_pipeline(None, overrides), None,  # the shipped sim (not a local folder)
                f"a bag written by ctl-data simulate ({what}): pipeline sim")
    d, text = draft_text(bag, Path(bag).stem or "pipeline",
                         f"{bag}: the pipeline init-pipeline writes")
    cfg = pipeline_from_dict(yaml.safe_load(text), overrides, source=f"{bag}: init-pipeline")
    picks = ", ".join(f"{k} {d.topic(k)}" for k in ("odom", "cmd", "cloud") if d.topic(k))
    line = f"the pipeline init-pipeline writes for it: {picks}, frames {d.odom_frame} -> " \
        f"{d.base_frame}"
    if cfg.traction.measured_motion != "odom":
        line += f"; motion measured by {cfg.topics.imu}" + (f" and {cfg.topics.gps}"
                                                            if cfg.topics.gps else "")
    if d.drive is not None:
        from ctl_data.init_pipeline.drive import summary

        line += f"; drive: {summary(d.drive)}"
    if d.notes:
        line += f"; not decided: {', '.join(n.key for n in d.notes)}"
    return cfg, text, line


def init_pipeline(bag: str | Path, out: str | Path, name: str | None = None) -> Draft:
    """Survey ``bag``, decide its pipeline, write it to ``out`` (never over an existing file).

    The text is checked with the pipeline loader before it is written; what could not be
    decided is logged as a warning (and is in the file's comments).

    Args:
        bag: A bag of the robot: an MCAP file, a rosbag2 folder or a ROS 1 ``.bag``.
        out: The pipeline YAML to write; it must not exist.
        name: The pipeline's name; None: the stem of ``out``.

    Returns:
        The draft that was written (its picks, frames and the notes of what was not decided).

    Raises:
        ConfigError: ``out`` exists or cannot be written, or the written text does not load as a
            pipeline.
        BagError: ``bag`` is missing or not a readable bag.
        MessageError: a tf or point-cloud message of the bag cannot be decoded.
    """
    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out}: already exists; init-pipeline never overwrites a file: give "
                          "another --out, or remove it first")
    d, text = draft_text(bag, name or out.stem, str(out))
    try:
        atomic_write_text(out, text)
    except OSError as err:
        raise ConfigError(f"{out}: cannot write the pipeline: {err}") from err
    for n in d.notes:
        log.warning("not decided: %s: %s", n.key, n.text)
    return d
