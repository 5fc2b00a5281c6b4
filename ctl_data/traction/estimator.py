"""The traction estimator: odometry + commands -> EKF + RTS smoother -> the states table.

:func:`estimate_traction` is a pure function over the arrays the orchestrator decoded from a bag
(``ctl_data.extract``); it never opens a bag. Its table conforms to ``schemas/states.json``.
The label is the smoothed traction ``xi_x, xi_z`` (``traction.smoother``; when it is off the
smoothed columns repeat the filtered ones and the stats say so).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pyarrow as pa

from ctl_data.arrow_arrays import arrow_array
from ctl_data.arrow_schemas import arrow_schema
from ctl_data.config import OdometryConfig, TopicsConfig, TractionConfig
from ctl_data.errors import StageError
from ctl_data.traction.command import DriveModel
from ctl_data.traction.filter import XI_X, XI_Z
from ctl_data.traction.inputs import (
    NS,
    Segment,
    body_twist,
    check_shape,
    finite_rows,
    ordered,
    resample_segment,
    split_at_gaps,
)
from ctl_data.traction.measured import MotionSensors, describe, measured_motion
from ctl_data.traction.quality import drive_warnings, measure_drive
from ctl_data.traction.smoother import filter_and_smooth


@dataclass(frozen=True)
class TractionResult:
    """The states table (schema ``states``) and what happened on the way (for the manifest)."""

    table: pa.Table
    stats: dict[str, Any] = field(default_factory=dict)


class TractionSections(Protocol):
    """The config sections the traction stage reads: a whole PipelineConfig has them, and
    extraction hands it a view of only these (so its cache key covers all it reads)."""

    @property
    def topics(self) -> TopicsConfig: ...
    @property
    def odometry(self) -> OdometryConfig: ...
    @property
    def traction(self) -> TractionConfig: ...


def _prepare(
    odom_ns: np.ndarray,
    odom: np.ndarray,
    cmd_ns: np.ndarray,
    cmd: np.ndarray,
    cfg: TractionSections,
    source: str,
) -> tuple[list[Segment], dict[str, Any]]:
    t = cfg.traction
    topics = cfg.topics
    dt_ns = int(round(NS / t.rate_hz))
    gap_ns = int(round(t.max_gap * NS))
    odom_ns = np.asarray(odom_ns, dtype=np.int64)
    cmd_ns = np.asarray(cmd_ns, dtype=np.int64)
    odom = np.asarray(odom, dtype=np.float64)
    cmd = np.asarray(cmd, dtype=np.float64)
    if odom.size == 0 and odom.ndim == 1:
        odom = odom.reshape(0, 6)
    if cmd.size == 0 and cmd.ndim == 1:
        cmd = cmd.reshape(0, 2)
    check_shape(odom_ns, odom, 6, f"odometry ({topics.odom})", source)
    check_shape(cmd_ns, cmd, 2, f"commands ({topics.cmd})", source)
    if len(odom_ns) == 0:
        raise StageError(f"{source}: no odometry messages on {topics.odom} (topics.odom); "
                         f"traction needs odometry")
    if len(cmd_ns) == 0:
        raise StageError(
            f"{source}: commands never arrive: no messages on {topics.cmd} (topics.cmd); "
            f"traction needs the velocity commands (if they are on another topic, use "
            f"--set topics.cmd=/your/topic)"
        )
    n_odom_in, n_cmd_in = len(odom_ns), len(cmd_ns)
    odom_ns, odom, bad_odom = finite_rows(odom_ns, odom, "topics.odom", topics.odom, source,
                                          t.max_bad_fraction)
    cmd_ns, cmd, bad_cmd = finite_rows(cmd_ns, cmd, "topics.cmd", topics.cmd, source,
                                       t.max_bad_fraction)
    odom_ns, odom, odom_order = ordered(odom_ns, odom, "topics.odom", topics.odom, source, gap_ns)
    cmd_ns, cmd, cmd_order = ordered(cmd_ns, cmd, "topics.cmd", topics.cmd, source, gap_ns)
    span = (odom_ns[-1] - odom_ns[0]) / NS if len(odom_ns) else 0.0
    if span < dt_ns / NS:
        raise StageError(
            f"{source}: odometry on {topics.odom} (topics.odom) spans {span:.3f} s, shorter "
            f"than one filter step ({dt_ns / NS:g} s at traction.rate_hz={t.rate_hz:g})"
        )
    vel = body_twist(odom, cfg.odometry.twist_frame)
    pieces, splits = split_at_gaps(odom_ns, gap_ns)
    segments: list[Segment] = []
    dropped = 0
    drive = DriveModel.from_config(t)
    for sl in pieces:
        seg = resample_segment(odom_ns[sl], odom[sl], vel[sl], cmd_ns, cmd, dt_ns, drive)
        if seg is None:
            dropped += 1
        else:
            segments.append(seg)
    if not segments:
        raise StageError(
            f"{source}: odometry on {topics.odom} (topics.odom) has {len(pieces)} stretches "
            f"between gaps > traction.max_gap={t.max_gap:g} s and none is longer than one "
            f"filter step ({dt_ns / NS:g} s)"
        )
    if all(seg.cmd_stale.all() for seg in segments):
        raise StageError(
            f"{source}: commands never arrive while the robot is recorded: none of the "
            f"{len(cmd_ns)} messages on {topics.cmd} (topics.cmd) is within "
            f"traction.stale_cmd_timeout={t.stale_cmd_timeout:g} s before an odometry state "
            f"(commands {cmd_ns[0]}..{cmd_ns[-1]} ns, odometry {odom_ns[0]}..{odom_ns[-1]} ns)"
        )
    stats: dict[str, Any] = {
        "n_odom": n_odom_in,
        "n_cmd": n_cmd_in,
        "nan_skipped": {"topics.odom": bad_odom, "topics.cmd": bad_cmd},
        "reordered": {"topics.odom": odom_order["reordered"],
                      "topics.cmd": cmd_order["reordered"]},
        "duplicates": {"topics.odom": odom_order["duplicates"],
                       "topics.cmd": cmd_order["duplicates"]},
        "splits": splits,
        "segments": len(segments),
        "segments_dropped_short": dropped,
    }
    return segments, stats


def _filter_segment(seg: Segment, cfg: TractionSections, sensors: MotionSensors | None = None,
                    counts: dict[str, int] | None = None) -> dict[str, np.ndarray]:
    t = cfg.traction
    meas = np.concatenate([seg.pose, seg.body_vel], axis=1)
    # Observability follows what the wheels are asked to do: the reached, delayed, lagged
    # command; a saturated axis left out (saturation=drop) is not observed either.
    observable = np.abs(seg.actuated) >= t.deadband
    drop = t.saturation == "drop"
    if drop:
        observable &= ~seg.saturated
    measured = r_motion = None
    if sensors is not None:  # the IMU (and GPS) measure the motion (ctl_data.traction.measured)
        meas, measured, observable, r_motion, seen = measured_motion(seg, meas, observable,
                                                                     sensors, t)
        for k, v in seen.items():
            if counts is not None:
                counts[k] = counts.get(k, 0) + v
    if t.clip_reverse:
        meas[:, 3] = np.maximum(meas[:, 3], 0.0)
    # bounded memory, the bits of run_ekf + rts_smooth (ctl_data.traction.smoother)
    fs = filter_and_smooth(meas, seg.actuated, observable, t, smooth=t.smoother,
                           measured=measured, r_motion=r_motion)
    yaw = (seg.pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return {
        "stamp": seg.stamp,
        "x": seg.pose[:, 0],
        "y": seg.pose[:, 1],
        "yaw": yaw,
        "vx": seg.body_vel[:, 0] if sensors is None else meas[:, 3],
        "wz": seg.body_vel[:, 1] if sensors is None else meas[:, 4],
        "v_cmd": seg.cmd[:, 0],
        "w_cmd": seg.cmd[:, 1],
        "xi_x": fs.x_smooth[:, XI_X],
        "xi_z": fs.x_smooth[:, XI_Z],
        "xi_x_var": np.maximum(fs.var_smooth[:, XI_X], 0.0),
        "xi_z_var": np.maximum(fs.var_smooth[:, XI_Z], 0.0),
        "xi_x_filt": fs.x_filt[:, XI_X],
        "xi_z_filt": fs.x_filt[:, XI_Z],
        "xi_x_filt_var": fs.var_filt[:, XI_X],
        "xi_z_filt_var": fs.var_filt[:, XI_Z],
        "observable_x": observable[:, 0],
        "observable_z": observable[:, 1],
        "cmd_stale": seg.cmd_stale,
        "cmd_held": seg.cmd_held,
        "saturated_x": seg.saturated[:, 0],
        "saturated_z": seg.saturated[:, 1],
        "excluded": seg.saturated.any(axis=1) if drop else np.zeros(len(seg.stamp), bool),
        "v_drive": seg.actuated[:, 0],
        "w_drive": seg.actuated[:, 1],
    }


def estimate_traction(
    odom_ns: np.ndarray,
    odom: np.ndarray,
    cmd_ns: np.ndarray,
    cmd: np.ndarray,
    cfg: TractionSections,
    source: str,
    sensors: MotionSensors | None = None,
) -> TractionResult:
    """Traction labels of one recording.

    Args:
        odom_ns: (N,) int64 odometry stamps, ns, in arrival order.
        odom: (N, 6) rows ``x, y, yaw, twist_linear_x, twist_linear_y, twist_angular_z``
            (:func:`ctl_data.bags.decode.odometry_row`).
        cmd_ns: (M,) int64 command stamps, ns, in arrival order.
        cmd: (M, 2) command rows ``v, w`` (:func:`~ctl_data.bags.decode.twist_row`).
        cfg: the topics, odometry and traction sections.
        source: the bag path; it prefixes every error message.
        sensors: with ``traction.measured_motion=imu``, the IMU's yaw rates and GPS fixes that
            measure the motion (the odometry then gives the pose only; :mod:`~ctl_data.
            traction.measured`).

    Returns:
        The states table and the stats the manifest records.

    Raises:
        StageError: the arrays have the wrong shape, or too little usable odometry or commands
            remain (NaN rows, gaps, stale commands) to label any state.
        MessageError: more messages of a topic than ``traction.max_bad_fraction`` are NaN or
            infinite, or time goes backwards by more than ``traction.max_gap`` (a clock reset).
    """
    segments, stats = _prepare(odom_ns, odom, cmd_ns, cmd, cfg, source)
    # the drive measured against the odometry (not where other sensors measure the motion)
    evidence = None if sensors is not None else measure_drive(
        odom_ns, body_twist(np.asarray(odom, np.float64).reshape(-1, 6),
                            cfg.odometry.twist_frame), cmd_ns, cmd, cfg.traction)
    counts: dict[str, int] = {}
    parts = [_filter_segment(seg, cfg, sensors, counts) for seg in segments]
    schema = arrow_schema("states")
    # one segment (the usual case) is its own columns: no copy of every column of a long bag
    cols: dict[str, np.ndarray] = dict(parts[0]) if len(parts) == 1 else {
        name: np.concatenate([p[name] for p in parts]) for name in parts[0]
    }
    cols["segment"] = np.concatenate(
        [np.full(len(p["stamp"]), i, np.int32) for i, p in enumerate(parts)]
    )
    del parts
    table = pa.Table.from_arrays([arrow_array(cols[f.name], f.type) for f in schema],
                                 schema=schema)
    n = len(cols["stamp"])
    stats.update(
        n_states=n,
        smoothed=bool(cfg.traction.smoother),
        filter="filterpy.kalman.ExtendedKalmanFilter + extended RTS smoother",
        cmd_stale=int(cols["cmd_stale"].sum()),
        unobservable_x=int((~cols["observable_x"]).sum()),
        unobservable_z=int((~cols["observable_z"]).sum()),
        **({"measured": describe(sensors, counts, cfg.traction, cfg.topics.imu,
                                 cfg.topics.gps)} if sensors is not None else {}),
        start_ns=int(cols["stamp"][0]),
        end_ns=int(cols["stamp"][-1]),
        flags=flag_shares(cols, cfg.traction),
        drive=evidence.to_dict() if evidence is not None else None,
    )
    stats["warnings"] = (drive_warnings(evidence, cfg.traction) if evidence is not None else []) \
        + stats["flags"]["warnings"]
    return TractionResult(table, stats)


#: A bag whose moving states are flagged more than this share gets a warning: its labels are
#: dominated by states where the bag cannot say, or only indirectly says, what the traction was.
FLAGGED_WARN_SHARE = 0.5
FLAGS = ("saturated_x", "saturated_z", "cmd_held", "stale_zero", "excluded")


def flag_shares(cols: dict[str, np.ndarray], t: TractionConfig) -> dict[str, Any]:
    """Per flag, the share of the moving states it marks (moving: measured or commanded speed
    or yaw rate beyond ``traction.deadband``), which flags removed states from the samples, and
    the warning when the flagged share passes :data:`FLAGGED_WARN_SHARE`.

    ``stale_zero``: a stale command taken as zero while the robot moved (its label is pulled
    to 1, not observed); ``excluded``: left out of samples (``traction.saturation=drop``)."""
    db = t.deadband
    moving = ((np.abs(cols["vx"]) >= db) | (np.abs(cols["wz"]) >= db)
              | (np.abs(cols["v_cmd"]) >= db) | (np.abs(cols["w_cmd"]) >= db))
    marks = {
        "saturated_x": cols["saturated_x"], "saturated_z": cols["saturated_z"],
        "cmd_held": cols["cmd_held"], "stale_zero": cols["cmd_stale"] & ~cols["cmd_held"],
        "excluded": cols["excluded"],
    }
    n = int(moving.sum())
    share = {k: round(float((m & moving).sum()) / n, 4) if n else 0.0 for k, m in marks.items()}
    flagged = np.zeros(len(moving), bool)
    for k in FLAGS[:-1]:
        flagged |= marks[k]
    any_share = round(float((flagged & moving).sum()) / n, 4) if n else 0.0
    out: dict[str, Any] = {
        "moving_states": n, "share_of_moving": share, "flagged_share": any_share,
        "removed_by": {"excluded": share["excluded"]}, "warn_share": FLAGGED_WARN_SHARE,
        "warnings": [],
    }
    if any_share > FLAGGED_WARN_SHARE:
        top = sorted(FLAGS[:-1], key=lambda k: -share[k])[:2]
        out["warnings"].append(
            f"{any_share:.0%} of the {n} moving states are flagged (more than "
            f"{FLAGGED_WARN_SHARE:.0%}: "
            + ", ".join(f"{k} {share[k]:.0%}" for k in top)
            + "): the labels of this bag are dominated by states where the commands do not say "
            "directly what the drive did")
    return out
