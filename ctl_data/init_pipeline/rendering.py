"""The YAML file of ``ctl-data init-pipeline``: a :class:`~ctl_data.init_pipeline.decide.Draft`
written as a commented pipeline, with the survey's facts (topics, rates, frames, the tf tree)
in its comments. It reads the :class:`~ctl_data.init_pipeline.survey.Survey` it is given and
opens no bag; the same draft and survey give the same bytes.
"""

from __future__ import annotations

import re
import textwrap
import typing
from typing import Any

import yaml

from ctl_data import __version__
from ctl_data.config import PipelineConfig, TopicsConfig
from ctl_data.init_pipeline.decide import Draft
from ctl_data.init_pipeline.drive import traction_lines
from ctl_data.init_pipeline.survey import Edge, Survey, TopicFacts
from ctl_data.yamlio import one_line

#: The robot section's values a bag cannot give (the defaults of :class:`RobotConfig`).
ROBOT_DEFAULTS = PipelineConfig().robot


def _scalar(value: Any) -> str:
    """A YAML scalar or flow list that reads back as ``value``."""
    if value is None:
        return "null"
    if isinstance(value, str):
        plain = value and not re.search(r"[:#'\"{}\[\],&*!|>%@`]|^\s|\s$|^-", value)
        return value if plain and yaml.safe_load(value) == value else \
            '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    return yaml.safe_dump(value, default_flow_style=True).split("\n")[0].removesuffix(" ...")


def _nullable(key: str) -> bool:
    """Whether ``topics.<key>`` may be null (the robot has no such input)."""
    return type(None) in typing.get_args(TopicsConfig.model_fields[key].annotation)


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _comment(text: str, indent: str = "", width: int = 96) -> list[str]:
    """``text`` as ``#`` lines wrapped to ``width``."""
    hang = "  " if text.startswith("- ") else ""
    return [f"{indent}# {line}" for line in
            textwrap.wrap(one_line(text), width - len(indent) - 2, break_on_hyphens=False,
                          subsequent_indent=hang)] or [f"{indent}#"]


def _tree_lines(s: Survey) -> list[str]:
    children: dict[str, list[Edge]] = {}
    for e in s.edges.values():
        children.setdefault(e.parent, []).append(e)
    roots = sorted(p for p in children if p not in s.edges)
    lines: list[str] = []

    def walk(frame: str, depth: int) -> None:
        for e in sorted(children.get(frame, []), key=lambda e: e.child):
            kind = "static" if e.static else "dynamic"
            lines.append(one_line(f"#   {'  ' * depth}{e.parent} -> {e.child}  ({kind}, "
                                  f"{e.topic})"))
            walk(e.child, depth + 1)

    for root in roots:
        walk(root, 0)
    return lines


def _describe(t: TopicFacts) -> str:
    text = f"{t.msgtype}, {t.info.count} message{'' if t.info.count == 1 else 's'}"
    if t.info.rate_hz >= 0.1:
        text += f", {t.info.rate_hz:.1f} Hz"
    if t.child is not None:
        return f"{text}, {t.frame or '(no frame)'} -> {t.child or '(no child frame)'}"
    return f"{text}, frame {t.frame}" if t.frame else text


def _range_lines(d: Draft) -> list[str]:
    """The elevation settings of a laser (:mod:`ctl_data.init_pipeline.sensors`)."""
    r = d.range_sensor
    assert r is not None
    out = _comment(_cap(r.why) + ".", "  ")
    out.append(f"  resolution: {_scalar(r.resolution)}")
    for key, value in r.settings.items():
        why = r.reasons.get(key)
        if why:
            out += _comment(_cap(why) + ".", "  ")
        out.append(f"  {key}: {_scalar(value)}")
    return out


def render(d: Draft, s: Survey) -> str:
    """The draft as a commented YAML pipeline (same survey and name -> same bytes)."""
    undecided = d.notes
    out = [one_line(f"# Pipeline `{d.name}`, written by `ctl-data init-pipeline` (ctl "
                    f"{__version__}) from"),
           one_line(f"# {s.path} ({s.storage}, {s.duration_s:.1f} s, {len(s.topics)} topics)."),
           "# Every key is documented in ctl_data/config.py; a key not written here takes its",
           "# default there. Check the choices below, then: ctl-data extract BAG --pipeline "
           "THIS_FILE"]
    if undecided:
        out.append("#")
        out.append("# Not decided from the bag (set these by hand):")
        for n in undecided:
            out += _comment(f"- {n.key}: {n.text}", "", 96)
    out += ["", f"name: {_scalar(d.name)}", "", "robot:"]
    robot = ROBOT_DEFAULTS
    if d.wheel_offsets is not None:
        out += _comment(f"Ground contacts (x forward, y left, m) FL, FR, RL, RR {d.wheels_why}.",
                        "  ")
        offsets = d.wheel_offsets
    else:
        out += _comment("Not in the bag: wheel contact points (x forward, y left) in frames.base, "
                        "m: FL, FR, RL, RR (the defaults: a Jackal's).", "  ")
        offsets = list(robot.wheel_offsets)
    out.append(f"  wheel_offsets: {_scalar([list(o) for o in offsets])}")
    if d.v_limits is not None and d.w_limits is not None:
        out += _comment(f"Limits {d.limits_why}; set the robot's own if you know them.", "  ")
        v_lim, w_lim = d.v_limits, d.w_limits
    else:
        out += _comment("No commands to read limits from: the defaults; set the robot's own.",
                        "  ")
        v_lim, w_lim = robot.v_limits, robot.w_limits
    out.append(f"  v_limits: {_scalar(list(v_lim))}     # m/s")
    out.append(f"  w_limits: {_scalar(list(w_lim))}    # rad/s")
    out.append(f"  height: {_scalar(robot.height)}    # m, not in a bag")
    out += ["", "frames:"]
    out += _comment(f"From {d.frames_why}.", "  ")
    out.append(f"  odom: {_scalar(d.odom_frame)}")
    out.append(f"  base: {_scalar(d.base_frame)}")
    if d.odom_twist is not None:
        out += ["", "odometry:"]
        out += _comment(_cap(d.odom_twist.text(d.topic("odom") or "")) + ".", "  ")
        out.append(f"  twist_frame: {d.odom_twist.frame or 'body'}")
    if d.cmd_twist is not None and d.cmd_twist.frame is not None:
        out += ["", "odometry:"] if d.odom_twist is None else []
        out += _comment(f"Of topics.cmd: {d.cmd_twist.text(d.topic('cmd') or '')}.", "  ")
        out.append(f"  cmd_twist_frame: {d.cmd_twist.frame}")
    drive = traction_lines(d.drive, PipelineConfig().traction) if d.drive is not None else []
    if d.rate_hz is not None or d.measured is not None \
            or any(not line.lstrip().startswith("#") for line in drive):
        out += ["", "traction:"]
    elif drive:  # only comments: no section (an empty one reads as null)
        out += ["", "# traction: (nothing set from the bag; the defaults)"]
    if d.rate_hz is not None:
        odom_t = s.topics[d.topic("odom") or ""]
        out += _comment(f"The filter clock at the odometry's rate ({odom_t.info.rate_hz:.1f} Hz; "
                        "the default is faster).", "  ")
        out.append(f"  rate_hz: {_scalar(d.rate_hz)}")
    out += drive  # the drive measured on the bag (init_pipeline/drive.py)
    if d.measured is not None:
        out += _comment("No velocity command: the odometry is the command and the IMU's yaw "
                        "rate measures the turns (xi_z); " + d.measured.gps_why + ".", "  ")
        out.append("  measured_motion: imu")
        out += _comment(_cap(d.measured.why) + ".", "  ")
        out.append(f"  imu_yaw_axis: {_scalar(d.measured.axis)}")
    if d.footprint_radius is not None or d.range_sensor is not None:
        out += ["", "elevation:"]
    if d.footprint_radius is not None:
        out += _comment(_cap(d.footprint_why) + ".", "  ")
        out.append(f"  footprint_radius: {_scalar(d.footprint_radius)}")
    if d.range_sensor is not None:
        out += _range_lines(d)
    out += ["", "topics:"]
    for key in ("odom", "cmd", "cloud", "image", "camera_info", "tf_static"):
        p = d.picks[key]
        t = s.topics.get(p.topic) if p.topic else None
        if p.why:
            out += _comment(_cap(p.why) + (f": {_describe(t)}" if t else "") + ".", "  ")
        if key == "cmd" and d.cmd_twist is not None:
            out += _comment(_cap(d.cmd_twist.text(p.topic or "")) + ".", "  ")
        if p.candidates:
            out += _comment("Other candidates: " + ", ".join(
                f"{c} [{s.topics[c].msgtype}]" for c in p.candidates) + ".", "  ")
        if p.topic is not None and key in ("image", "camera_info"):
            # features need weights and an encoder: written for the user to switch on
            out += [f"  # {key}: {_scalar(p.topic)}", f"  {key}: null"]
        elif p.topic is None and not _nullable(key):
            # left out: its default names a topic the bag lacks, so extract says which it has
            out.append(f"  # {key}: (none found; default {TopicsConfig.model_fields[key].default})")
        else:
            out.append(f"  {key}: {_scalar(p.topic)}")
    if d.measured is not None:
        imu = s.topics[d.measured.imu]
        out += _comment(f"The IMU whose yaw rate measures the turns: {_describe(imu)}.", "  ")
        out.append(f"  imu: {_scalar(d.measured.imu)}")
        if d.measured.gps is not None:
            out += _comment(f"The GPS: {_describe(s.topics[d.measured.gps])}.", "  ")
        out.append(f"  gps: {_scalar(d.measured.gps)}")
    if s.edges:
        read = "" if s.read_all else f"; its first {s.read_s:.0f} s"
        out += ["", f"# The bag's tf tree (parent -> child; first transform of each edge{read}):"]
        out += _tree_lines(s)
    elif d.picks["cloud"].topic or d.picks["image"].topic:
        out += ["", "# The bag has no tf: sensor frames other than frames.odom and frames.base "
                "need 'extrinsics'."]
    out += ["", "contacts:"]
    out += _comment("Geometry only: the samples read the geometric layer"
                    + (" (the camera's features: see the notes above)." if d.camera else "."),
                    "  ")
    out.append("  layers: [geo_trav]")
    return "\n".join(out) + "\n"


