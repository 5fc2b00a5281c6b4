"""The drive between command and motion (ctl_data/traction/command.py) and its measurement
(ctl_data/traction/quality.py): on generated runs of a robot on a perfect floor (traction 1)
whose drive has a dead time, capped wheel speeds, reverses, or keeps executing a stale command,
the labels are close to 1 once the pipeline models it, and the measurement finds it."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ctl_data.config import PipelineConfig
from ctl_data.pipeline_file import load_pipeline
from ctl_data.traction import estimate_traction
from ctl_data.traction.command import reached
from ctl_data.traction.estimator import FLAGGED_WARN_SHARE, flag_shares
from ctl_data.traction.inputs import body_twist
from ctl_data.traction.quality import DriveEvidence, drive_warnings, measure_drive

NS = 1_000_000_000
HALF_TRACK = 0.125


def flat_floor_run(steps: list[tuple[float, float, float]], delay: float = 0.0,
                   wheel_cap: float | None = None, cmd_hz: float = 10.0, odom_hz: float = 20.0,
                   cmd_until: float | None = None, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A differential drive on a perfect floor: ``steps`` (seconds, v, w) of commands, published
    at ``cmd_hz`` (until ``cmd_until``: the robot keeps its last command), followed ``delay`` s
    late with the wheel speeds ``v +- w b`` capped at ``wheel_cap`` (both scaled together);
    odometry (pose, body twist, small noise) at ``odom_hz``."""
    fine = 1000
    plan = np.concatenate([np.tile([v, w], (int(round(s * fine)), 1)) for s, v, w in steps])
    n = len(plan)
    t = np.arange(n) / fine
    cmd_t = np.arange(0, n / fine, 1 / cmd_hz)
    if cmd_until is not None:
        cmd_t = cmd_t[cmd_t < cmd_until]
    cmd = plan[np.round(cmd_t * fine).astype(int)]
    # what the robot executes: the last command received, `delay` s late
    k = np.searchsorted(cmd_t, t - delay, side="right") - 1
    u = np.where((k >= 0)[:, None], cmd[np.maximum(k, 0)], 0.0)
    if wheel_cap is not None:
        wheel = np.maximum(np.abs(u[:, 0] + u[:, 1] * HALF_TRACK),
                           np.abs(u[:, 0] - u[:, 1] * HALF_TRACK))
        u = u * np.minimum(1.0, wheel_cap / np.maximum(wheel, 1e-12))[:, None]
    v, w = u[:, 0], u[:, 1]
    psi = np.concatenate([[0.0], np.cumsum(w[:-1]) / fine])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(psi[:-1])) / fine])
    y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(psi[:-1])) / fine])
    o = np.arange(0, n, int(fine / odom_hz))
    rng = np.random.default_rng(seed)
    odom = np.stack([x[o], y[o], np.angle(np.exp(1j * psi[o])),
                     v[o] + rng.normal(0, 0.005, len(o)), np.zeros(len(o)),
                     w[o] + rng.normal(0, 0.005, len(o))], axis=1)
    return (np.round(t[o] * NS).astype(np.int64), odom, np.round(cmd_t * NS).astype(np.int64),
            cmd)


def _cfg(**traction: object) -> PipelineConfig:
    return load_pipeline("sim", {f"traction.{k}": v for k, v in {
        "actuator_tau_v": 0.0, "actuator_tau_w": 0.0, **traction}.items()})


def _measure(run: tuple[np.ndarray, ...], cfg: PipelineConfig) -> DriveEvidence:
    on, o, cn, c = run
    ev = measure_drive(on, body_twist(o, "body"), cn, c, cfg.traction)
    assert ev is not None
    return ev


STARTS = [(1.0, 0.0, 0.0), (2.0, 0.4, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.5), (1.0, 0.0, 0.0)] * 4


def test_dead_time_is_measured_and_modelled() -> None:
    run = flat_floor_run(STARTS, delay=0.4)
    ev = _measure(run, _cfg())
    assert ev is not None
    for lag in ev.lag:
        assert lag.found
        assert abs(lag.delay + lag.tau - 0.4) <= 0.06
    lines = drive_warnings(ev, _cfg().traction)
    assert any(re.search(r"forward speed follows the command 0\.[34]\d s late", w)
               and "set traction.actuator_delay_v=0.3" in w for w in lines), lines
    plain = estimate_traction(*run, _cfg(), "g").table.to_pandas()
    modelled = estimate_traction(*run, _cfg(actuator_delay_v=0.4, actuator_delay_w=0.4),
                                 "g").table.to_pandas()
    x = modelled.observable_x
    # without the dead time every start reads as slip; with it the labels stay at 1
    assert (plain.xi_x[plain.observable_x] < 0.6).mean() > 0.1
    assert (modelled.xi_x[x] - 1).abs().quantile(0.75) < 0.05  # plain: 0.35
    assert (modelled.xi_x[x] < 0.6).mean() < 0.25 * (plain.xi_x[plain.observable_x] < 0.6).mean()
    assert abs(modelled.xi_z[modelled.observable_z].median() - 1) < 0.03
    ok = estimate_traction(*run, _cfg(actuator_delay_v=0.4, actuator_delay_w=0.4), "g")
    assert not [w for w in ok.stats["warnings"] if "late" in w]


def test_reached_scales_into_the_wheel_set_or_clips_each_axis() -> None:
    cmd = np.array([[0.5, 0.0], [0.5, 2.0], [0.1, 0.5], [-0.5, -1.0]])
    wheels = reached(cmd, (0.3, 2.4), "wheels")
    np.testing.assert_allclose(wheels[0], [0.3, 0.0])
    load = np.abs(wheels[:, 0]) / 0.3 + np.abs(wheels[:, 1]) / 2.4
    assert np.all(load <= 1 + 1e-12)
    np.testing.assert_allclose(wheels[1, 1] / wheels[1, 0], 4.0)  # the curvature kept
    np.testing.assert_allclose(wheels[2], cmd[2])  # inside: unchanged
    np.testing.assert_allclose(reached(cmd, (0.3, None), "axes")[:, 0], [0.3, 0.3, 0.1, -0.3])


SATURATING = [(1.0, 0.0, 0.0), (3.0, 0.2, 0.0), (1.0, 0.0, 0.0), (3.0, 0.5, 0.0),
              (1.0, 0.0, 0.0), (3.0, 0.5, 2.0), (1.0, 0.0, 0.0), (3.0, 0.0, 1.0)] * 3


def test_saturation_is_measured_flagged_and_labelled_against_the_reachable_command() -> None:
    run = flat_floor_run(SATURATING, wheel_cap=0.3)
    reach = _measure(run, _cfg()).reach
    assert reach.shape == "wheels"
    # the turn on the spot (1 rad/s) is not saturated: w_max is seen only through the curves
    assert abs(reach.v - 0.3) < 0.015
    assert abs(reach.w - 0.3 / HALF_TRACK) < 0.4
    plain = estimate_traction(*run, _cfg(), "g")
    assert any("reachable_v" in w for w in plain.stats["warnings"])
    cfg = _cfg(reachable_v=0.3, reachable_w=0.3 / HALF_TRACK)
    d = estimate_traction(*run, cfg, "g").table.to_pandas()
    fast = d.v_cmd >= 0.45
    assert d.saturated_x[fast].mean() > 0.9
    assert not d.saturated_x[d.v_cmd.between(0.1, 0.25)].any()
    assert (plain.table.column("xi_x").to_numpy()[fast] < 0.7).mean() > 0.8  # read as slip
    assert abs(d.xi_x[fast & d.observable_x].median() - 1) < 0.05
    assert abs(d.xi_z[d.saturated_z & d.observable_z].median() - 1) < 0.05
    assert not d.excluded.any()
    drop = estimate_traction(*run, _cfg(reachable_v=0.3, reachable_w=2.4, saturation="drop"),
                             "g").table.to_pandas()
    assert (drop.excluded == (drop.saturated_x | drop.saturated_z)).all()
    assert not drop.observable_x[drop.saturated_x].any()


def test_a_drive_with_slip_everywhere_is_not_read_as_saturation() -> None:
    # traction 0.6 on the fast commands only would look like a cap; traction that varies
    # with the ground scatters below the commands: no reachable set is claimed
    from tests.traction.runs import unicycle_run

    on, o, cn, c, _ = unicycle_run(seed=4, duration=120.0)
    ev = measure_drive(on, body_twist(o, "body"), cn, c, _cfg().traction)
    assert ev is not None
    assert ev.reach.v is None
    assert ev.reach.w is None


def test_reversing_is_the_traction_of_the_reverse_motion() -> None:
    run = flat_floor_run([(1.0, 0.0, 0.0), (4.0, -0.3, 0.0), (1.0, 0.0, 0.0)] * 3)
    d = estimate_traction(*run, _cfg(), "g").table.to_pandas()
    back = d.observable_x & (d.v_cmd < 0) & (d.stamp > d.stamp.iloc[0] + 0)
    assert abs(d.xi_x[back].median() - 1) < 0.05
    clipped = estimate_traction(*run, _cfg(clip_reverse=True), "g").table.to_pandas()
    assert clipped.xi_x[back].median() < 0.7  # the released code's clip: vx read as 0


def test_a_stale_command_is_held_while_the_robot_keeps_moving() -> None:
    # the command stream stops at 4 s; the robot keeps driving on its last command until 8 s,
    # when a zero command arrives ... simulated by a stop of the commands and of the motion
    steps = [(1.0, 0.0, 0.0), (7.0, 0.4, 0.3), (3.0, 0.0, 0.0)]
    on, o, cn, c = flat_floor_run(steps, cmd_until=4.0)
    moving = on < 8 * NS
    o[~moving, 3:] = 0.0  # the robot stopped at 8 s (say, a bumper)
    o[~moving, :3] = o[np.flatnonzero(moving)[-1], :3]
    held = estimate_traction(on, o, cn, c, _cfg(), "g")
    d = held.table.to_pandas()
    gap = (d.stamp > 4.6 * NS) & (d.stamp < 7.8 * NS)
    assert d.cmd_stale[gap].all()
    assert d.cmd_held[gap].all()
    assert (d.v_cmd[gap] == 0.4).all()
    assert d.observable_x[gap].all()
    assert abs(d.xi_x[gap].median() - 1) < 0.05
    after = d.stamp > 8.6 * NS
    assert not d.cmd_held[after].any()
    assert (d.v_cmd[after] == 0).all()
    flags = held.stats["flags"]
    assert flags["share_of_moving"]["cmd_held"] > 0.3
    zeroed = estimate_traction(on, o, cn, c, _cfg(stale_cmd_hold=False), "g").table.to_pandas()
    assert not zeroed.cmd_held.any()
    assert not zeroed.observable_x[gap].any()
    ev = measure_drive(on, body_twist(o, "body"), cn, c, _cfg().traction)
    assert ev is not None
    assert ev.holding.kept_moving == 1
    assert ev.holding.hold is True


@pytest.mark.parametrize("share", [0.2, 0.8])
def test_a_bag_dominated_by_flagged_states_gets_a_warning(share: float) -> None:
    n = 100
    flagged = np.arange(n) < share * n
    z = np.zeros(n, bool)
    cols = {"vx": np.full(n, 0.5), "wz": np.zeros(n), "v_cmd": np.full(n, 0.5),
            "w_cmd": np.zeros(n), "saturated_x": flagged, "saturated_z": z, "cmd_held": z,
            "cmd_stale": z, "excluded": z}
    out = flag_shares(cols, _cfg().traction)
    assert out["share_of_moving"]["saturated_x"] == share
    assert bool(out["warnings"]) == (share > FLAGGED_WARN_SHARE)
    if out["warnings"]:
        assert "saturated_x 80%" in out["warnings"][0]
