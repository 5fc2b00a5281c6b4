"""Traction stage: EKF + RTS smoother on generated odometry and commands (method.md section 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ctl_data.config import PipelineConfig
from ctl_data.errors import MessageError, StageError
from ctl_data.pipeline_file import load_pipeline
from ctl_data.tables import read_table, write_table
from ctl_data.traction import estimate_traction
from ctl_data.traction.filter import jacobian, motion, rts_smooth, run_ekf
from tests.traction.runs import NS, segment_errors, unicycle_run


@pytest.fixture(scope="module")
def cfg() -> PipelineConfig:
    return _cfg()


def _cfg(**traction: object) -> PipelineConfig:
    """The shipped sim pipeline, without actuator lag (the generated robot has none)."""
    c = load_pipeline("sim", {"traction.actuator_tau_v": 0.0, "traction.actuator_tau_w": 0.0})
    for k, v in traction.items():
        setattr(c.traction, k, v)
    return c


def _straight(n_odom: int = 500, v: float = 0.5, hz: float = 50.0) -> tuple[np.ndarray, ...]:
    t = np.arange(n_odom) / hz
    odom = np.zeros((n_odom, 6))
    odom[:, 0] = v * t
    odom[:, 3] = v
    cmd_t = np.arange(0, t[-1], 0.1)
    cmd = np.tile([v, 0.0], (len(cmd_t), 1))
    return (np.round(t * NS).astype(np.int64), odom, np.round(cmd_t * NS).astype(np.int64), cmd)


# -- model -------------------------------------------------------------------------------------
def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    dt = 0.1
    for _ in range(20):
        x = np.concatenate([rng.normal(0, 3, 2), rng.uniform(-4, 4, 1), rng.normal(0, 1, 2),
                            rng.uniform(0.2, 1.5, 2)])
        u = (float(rng.uniform(-1, 1)), float(rng.uniform(-0.5, 0.5)))
        f = jacobian(x, u, dt)
        num = np.empty((7, 7))
        h = 1e-6
        for j in range(7):
            e = np.zeros(7)
            e[j] = h
            num[:, j] = (motion(x + e, u, dt) - motion(x - e, u, dt)) / (2 * h)
        np.testing.assert_allclose(f, num, atol=1e-7)


def test_motion_is_paper_eq1() -> None:
    x = np.array([1.0, 2.0, 0.3, 0.0, 0.0, 0.8, 0.6])
    nxt = motion(x, (0.5, 0.2), 0.1)
    np.testing.assert_allclose(nxt, [1 + 0.1 * 0.8 * 0.5 * np.cos(0.3),
                                     2 + 0.1 * 0.8 * 0.5 * np.sin(0.3),
                                     0.3 + 0.1 * 0.6 * 0.2, 0.4, 0.12, 0.8, 0.6])


@pytest.mark.parametrize("zero_rows", [False, True])
def test_fast_update_equals_filterpy_update(zero_rows: bool) -> None:
    on, o, cn, c, _ = unicycle_run(duration=20.0)
    c[50:80] = 0.0  # a dead-band stretch: pseudo-measurement rows
    cfg = _cfg(zero_innovation_rows=zero_rows)
    t = np.arange(0, 19.9, 0.1)
    meas = np.stack([np.interp(t, on / NS, o[:, i]) for i in (0, 1, 2, 3, 5)], axis=1)
    meas[:, 2] = np.interp(t, on / NS, np.unwrap(o[:, 2]))
    u = c[np.searchsorted(cn / NS, t, side="right") - 1]
    obs = np.abs(u) >= cfg.traction.deadband
    fast = run_ekf(meas, u, obs, cfg.traction)
    ref = run_ekf(meas, u, obs, cfg.traction, reference=True)
    for a, b in ((fast.x_post, ref.x_post), (fast.p_post, ref.p_post),
                 (fast.x_prior, ref.x_prior), (fast.jac, ref.jac)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def _textbook_rts(fp: object) -> tuple[np.ndarray, np.ndarray]:
    xf, pf, xp, pp, f = (fp.x_post, fp.p_post, fp.x_prior, fp.p_prior, fp.jac)  # type: ignore
    xs, ps = xf.copy(), pf.copy()
    for k in range(len(xf) - 2, -1, -1):
        c = pf[k] @ f[k + 1].T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
    return xs, ps


@pytest.mark.parametrize("n", [2, 3, 17, 100, 333])
def test_smoother_equals_textbook_rts(cfg: PipelineConfig, n: int) -> None:
    on, o, cn, c, _ = unicycle_run(duration=40.0)
    t = np.arange(n) * 0.1
    meas = np.stack([np.interp(t, on / NS, o[:, i]) for i in (0, 1, 2, 3, 5)], axis=1)
    u = c[np.searchsorted(cn / NS, t, side="right") - 1]
    u[n // 3: n // 2] = 0.0
    fp = run_ekf(meas, u, np.abs(u) >= 0.05, cfg.traction)
    xs, ps = rts_smooth(fp)
    xr, pr = _textbook_rts(fp)
    np.testing.assert_allclose(xs, xr, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ps, pr, rtol=1e-7, atol=1e-12)


# -- accuracy ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_piecewise_constant_traction_per_segment_mean(cfg: PipelineConfig, seed: int) -> None:
    on, o, cn, c, truth = unicycle_run(seed=seed)
    res = estimate_traction(on, o, cn, c, cfg, "generated")
    ex, ez = segment_errors(res.table.to_pandas(), truth)
    assert np.max(np.abs(ex)) < 0.02, ex
    assert np.max(np.abs(ez)) < 0.04, ez


def _rmse(d: object, truth: dict[str, np.ndarray], col: str) -> float:
    stamp = d.stamp.to_numpy() / NS  # type: ignore[attr-defined]
    axis = col[:4]
    true = np.interp(stamp, truth["t"], truth[axis])
    cmd = d.v_cmd if axis == "xi_x" else d.w_cmd  # type: ignore[attr-defined]
    m = np.abs(cmd.to_numpy()) >= (0.2 if axis == "xi_x" else 0.1)
    return float(np.sqrt(np.mean((d[col].to_numpy()[m] - true[m]) ** 2)))  # type: ignore


def test_actuator_lag_model_recovers_traction_of_a_lagging_robot() -> None:
    on, o, cn, c, truth = unicycle_run(seed=3, duration=60.0, lag=(0.25, 0.15))
    lagged = _cfg(actuator_tau_v=0.25, actuator_tau_w=0.15)
    d = estimate_traction(on, o, cn, c, lagged, "generated").table.to_pandas()
    plain = estimate_traction(on, o, cn, c, _cfg(), "generated").table.to_pandas()
    for col in ("xi_x", "xi_z"):
        assert _rmse(d, truth, col) < 0.6 * _rmse(plain, truth, col)
        assert _rmse(d, truth, col) < 0.8 * _rmse(d, truth, f"{col}_filt")  # smoother helps
    ex, ez = segment_errors(d, truth)
    assert np.max(np.abs(ex)) < 0.03
    assert np.max(np.abs(ez)) < 0.05


def test_walk_before_motion_keeps_the_smoothed_label_in_step() -> None:
    # A traction step at t = 10 s (state 100): with the walk after the motion step the
    # smoother's xi_k answers for xi_(k+1), so the step shows up one state early.
    t = np.arange(0, 20, 0.02)
    xi = np.where(t >= 10.0 - 1e-9, 0.6, 1.0)
    v, w = 0.5 * xi, 0.3 * xi
    psi = np.concatenate([[0.0], np.cumsum(w[:-1]) * 0.02])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(psi[:-1])) * 0.02])
    y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(psi[:-1])) * 0.02])
    odom = np.stack([x, y, np.angle(np.exp(1j * psi)), v, 0 * t, w], axis=1)
    on = np.round(t * NS).astype(np.int64)
    cmd = np.tile([0.5, 0.3], (len(on[::5]), 1))
    centre = {}
    for walk in (True, False):
        d = estimate_traction(on, odom, on[::5], cmd, _cfg(walk_before_motion=walk), "g").table
        # number of states "still at 1": 100 for a label exactly in step with the truth
        centre[walk] = [float(((d.column(c).to_numpy() - 0.6) / 0.4).sum()) for c in
                        ("xi_x", "xi_z")]
    for before, after in zip(centre[True], centre[False], strict=True):
        assert abs(before - 100) < 0.6
        assert 0.9 < before - after < 1.1


def test_actuator_response_is_a_first_order_lag() -> None:
    from ctl_data.traction.inputs import actuator_response

    cmd_ns = np.arange(0, 21) * (NS // 10)  # a step to (1, 2) at 0, held until 2 s ...
    cmd = np.tile([1.0, 2.0], (len(cmd_ns), 1))
    stamp = np.arange(0, 40) * (NS // 10)  # ... then nothing: stale after 2.5 s
    a = actuator_response(stamp, cmd_ns, cmd, NS // 2, (0.25, 0.0))
    t = stamp / NS
    on = t <= 2.5
    np.testing.assert_allclose(a[on, 0], 1 - np.exp(-t[on] / 0.25), atol=1e-12)
    np.testing.assert_allclose(a[on, 1], 2.0)  # tau 0: no lag
    a25 = 1 - np.exp(-2.5 / 0.25)
    np.testing.assert_allclose(a[~on, 0], a25 * np.exp(-(t[~on] - 2.5) / 0.25), atol=1e-12)
    np.testing.assert_allclose(a[~on, 1], 0.0)


def test_table_conforms_to_schema_and_round_trips(cfg: PipelineConfig, tmp_path: Path) -> None:
    on, o, cn, c, _ = unicycle_run(duration=10.0)
    res = estimate_traction(on, o, cn, c, cfg, "generated")
    assert res.table.num_rows == res.stats["n_states"] == 100
    write_table(res.table, tmp_path / "states.parquet", "states")
    back = read_table(tmp_path / "states.parquet", "states")
    assert back.column("stamp").type == "int64"
    assert back.column("segment").type == "int32"
    assert np.all(np.diff(back.column("stamp").to_numpy()) == NS // 10)
    d = back.to_pandas()
    assert (d.xi_x_var <= d.xi_x_filt_var + 1e-12).all()  # smoothing never adds uncertainty
    assert (d.xi_z_var <= d.xi_z_filt_var + 1e-12).all()


# -- dead-band and stale commands --------------------------------------------------------------
def test_deadband_marks_unobservable_and_pulls_towards_one() -> None:
    on, o, cn, c = _straight(n_odom=2000)  # 40 s straight at xi_x = 1 ...
    o[:, 3] *= 0.6  # ... then make the true speed 0.6 of the command
    o[:, 0] *= 0.6
    c[200:, 0] = 0.0  # after 20 s: commanded to stop (robot keeps its odometry speed 0)
    o[1000:, 3] = 0.0
    o[1000:, 0] = o[999, 0]
    res = estimate_traction(on, o, cn, c, _cfg(), "generated").table.to_pandas()
    moving, stopped = res.stamp < 19.9 * NS, res.stamp > 35 * NS
    assert res.observable_x[moving].all()
    assert not res.observable_x[stopped].any()
    assert not res.observable_z.any()  # w_cmd = 0 throughout
    assert abs(res.xi_x_filt[res.stamp.between(15 * NS, 19.9 * NS)].mean() - 0.6) < 0.02
    assert (res.xi_x_filt[stopped] > 0.97).all()  # pulled home by the pseudo-measurement
    assert (res.xi_z_filt > 0.99).all()
    no_pull = estimate_traction(on, o, cn, c, _cfg(deadband_pull=False), "g").table.to_pandas()
    assert abs(no_pull.xi_x_filt[stopped].mean() - 0.6) < 0.05  # random walk: stays put


def test_stale_commands_count_as_zero() -> None:
    on, o, cn, c = _straight(n_odom=1000)  # 20 s
    keep = cn < 10 * NS  # the command stream stops after 10 s
    res = estimate_traction(on, o, cn[keep], c[keep], _cfg(stale_cmd_hold=False), "generated")
    d = res.table.to_pandas()
    last_cmd = cn[keep][-1]
    fresh = d.stamp <= last_cmd + 0.5 * NS
    assert not d.cmd_stale[fresh].any()
    assert d.cmd_stale[~fresh].all()
    assert (d.v_cmd[~fresh] == 0).all()
    assert (d.v_cmd[fresh] == 0.5).all()
    assert not d.observable_x[~fresh].any()
    assert res.stats["cmd_stale"] == int((~fresh).sum())


def test_states_before_the_first_command_are_stale() -> None:
    on, o, cn, c = _straight(n_odom=500)
    res = estimate_traction(on, o, cn[20:], c[20:], _cfg(), "generated").table.to_pandas()
    assert res.cmd_stale[res.stamp < cn[20]].all()
    assert not res.cmd_stale[res.stamp >= cn[20]].any()


def test_smoother_off_repeats_the_filter() -> None:
    on, o, cn, c, _ = unicycle_run(duration=10.0)
    res = estimate_traction(on, o, cn, c, _cfg(smoother=False), "generated")
    d = res.table.to_pandas()
    assert res.stats["smoothed"] is False
    assert (d.xi_x == d.xi_x_filt).all()
    assert (d.xi_z_var == d.xi_z_filt_var).all()


def test_zero_innovation_rows_only_shrink_the_variance() -> None:
    on, o, cn, c, _ = unicycle_run(duration=20.0)
    plain = estimate_traction(on, o, cn, c, _cfg(), "g").table.to_pandas()
    rows = estimate_traction(on, o, cn, c, _cfg(zero_innovation_rows=True), "g").table.to_pandas()
    obs = plain.observable_x.to_numpy()[10:]
    shrunk = rows.xi_x_filt_var.to_numpy()[10:] < plain.xi_x_filt_var.to_numpy()[10:]
    assert shrunk[obs].all()
    assert np.abs(rows.xi_x - plain.xi_x).max() < 0.01  # the estimate itself barely moves


def test_reverse_speed_is_clipped_for_the_filter_only() -> None:
    on, o, cn, c = _straight()
    o[:, 0], o[:, 3] = -o[:, 0], -0.5  # the robot backs away while commanded forward
    d = estimate_traction(on, o, cn, c, _cfg(clip_reverse=False), "g").table.to_pandas()
    assert abs(d.xi_x_filt.iloc[-10:].mean() + 1) < 0.05
    d = estimate_traction(on, o, cn, c, _cfg(clip_reverse=True), "g").table.to_pandas()
    assert (d.vx == -0.5).all()  # the table keeps the measured speed
    assert d.xi_x_filt.iloc[-10:].mean() > -0.7  # the filter saw vx = 0


# -- resampling --------------------------------------------------------------------------------
def test_resampling_interpolates_pose_and_unwraps_yaw() -> None:
    hz = 50.0
    t = np.arange(0, 10, 1 / hz) + 0.013  # odometry not on the filter grid
    yaw = 2.9 + 0.2 * t  # crosses +pi at t ~ 1.2 s
    odom = np.stack([0.5 * t, 0.1 * t ** 2, np.angle(np.exp(1j * yaw)), np.full_like(t, 0.5),
                     np.zeros_like(t), np.full_like(t, 0.2)], axis=1)
    on = np.round(t * NS).astype(np.int64)
    cn = np.round(np.arange(0, 10, 0.1) * NS).astype(np.int64)
    c = np.tile([0.5, 0.2], (len(cn), 1))
    d = estimate_traction(on, odom, cn, c, _cfg(), "generated").table.to_pandas()
    ts = d.stamp.to_numpy() / NS
    assert ts[0] == pytest.approx(0.013)
    assert np.allclose(np.diff(ts), 0.1)
    np.testing.assert_allclose(d.x, 0.5 * ts, atol=1e-9)
    np.testing.assert_allclose(d.y, 0.1 * ts ** 2, atol=2e-4)  # linear interp of a parabola
    np.testing.assert_allclose(np.angle(np.exp(1j * (d.yaw - (2.9 + 0.2 * ts)))), 0, atol=1e-9)
    assert (d.yaw >= -np.pi).all()
    assert (d.yaw < np.pi).all()


def test_parent_frame_twist_is_rotated_into_the_body() -> None:
    on, o, cn, c = _straight()
    yaw = 1.0  # drive straight along a 1 rad heading, twist given in the odom frame
    o[:, 0], o[:, 1] = np.cos(yaw) * o[:, 0], np.sin(yaw) * o[:, 0]
    o[:, 2] = yaw
    o[:, 3], o[:, 4] = 0.5 * np.cos(yaw), 0.5 * np.sin(yaw)
    cfg = _cfg()
    cfg.odometry.twist_frame = "parent"
    d = estimate_traction(on, o, cn, c, cfg, "generated").table.to_pandas()
    np.testing.assert_allclose(d.vx, 0.5, atol=1e-12)
    cfg.odometry.twist_frame = "body"
    d = estimate_traction(on, o, cn, c, cfg, "generated").table.to_pandas()
    np.testing.assert_allclose(d.vx, 0.5 * np.cos(yaw), atol=1e-12)


# -- bad input ---------------------------------------------------------------------------------
def test_nan_rows_are_skipped_and_counted() -> None:
    on, o, cn, c = _straight()
    o[[10, 20, 30], 3] = np.nan
    o[40, 0] = np.inf
    c[5, 1] = np.nan
    res = estimate_traction(on, o, cn, c, _cfg(), "generated")
    assert res.stats["nan_skipped"] == {"topics.odom": 4, "topics.cmd": 1}
    d = res.table.to_pandas()
    assert np.isfinite(d.drop(columns=["stamp"]).to_numpy(float)).all()


def test_too_many_nan_rows_is_an_error_naming_topic_and_stamp() -> None:
    on, o, cn, c = _straight()
    o[100:200, 3] = np.nan
    with pytest.raises(MessageError, match=rf"bag\.mcap: topics\.odom /odom: 100 of 500 .*"
                                           rf"first at stamp {on[100]} ns.*max_bad_fraction"):
        estimate_traction(on, o, cn, c, _cfg(), "bag.mcap")
    c[:, 0] = np.nan
    o[100:200, 3] = 0.5
    with pytest.raises(MessageError,
                       match=r"topics\.cmd /cmd_vel: 100 of 100 .*first at stamp 0 ns"):
        estimate_traction(on, o, cn, c, _cfg(), "bag.mcap")


def test_gap_splits_into_segments() -> None:
    on, o, cn, c = _straight(n_odom=1000)
    cut = (on > 8 * NS) & (on < 11 * NS)  # 3 s without odometry
    res = estimate_traction(on[~cut], o[~cut], cn, c, _cfg(), "generated")
    d = res.table.to_pandas()
    assert res.stats["segments"] == 2
    assert sorted(d.segment.unique()) == [0, 1]
    (split,) = res.stats["splits"]
    assert split["stamp"] == on[~cut][on[~cut] >= 11 * NS][0]
    assert split["gap_s"] >= 3.0
    assert np.all(np.diff(d.stamp) > 0)
    assert d.stamp[d.segment == 1].iloc[0] == split["stamp"]  # the clock restarts there


def test_short_stretches_between_gaps_are_dropped() -> None:
    on, o, cn, c = _straight(n_odom=1000)
    keep = (on < 5 * NS) | (on > 7 * NS)
    keep[np.flatnonzero(on > 7 * NS)[0] + 3: np.flatnonzero(on > 9 * NS)[0]] = False
    res = estimate_traction(on[keep], o[keep], cn, c, _cfg(), "generated")
    assert res.stats["segments"] == 2
    assert res.stats["segments_dropped_short"] == 1


def test_time_going_backwards_is_refused_with_the_stamp() -> None:
    on, o, cn, c = _straight(n_odom=1000)
    on[600:] -= 5 * NS  # clock reset: 5 s back
    with pytest.raises(MessageError, match=rf"bag\.mcap: topics\.odom /odom: time goes backwards "
                                           rf"by 4\.980 s at stamp {on[600]} ns.*split the bag"):
        estimate_traction(on, o, cn, c, _cfg(), "bag.mcap")


def test_small_reordering_is_repaired_and_counted() -> None:
    on, o, cn, c = _straight()
    ref = estimate_traction(on, o, cn, c, _cfg(), "generated").table
    order = np.arange(len(on))
    order[[100, 101]] = order[[101, 100]]
    dup = np.insert(order, 300, 300)  # plus a repeated message
    res = estimate_traction(on[dup], o[dup], cn, c, _cfg(), "generated")
    assert res.stats["reordered"]["topics.odom"] > 0
    assert res.stats["duplicates"]["topics.odom"] == 1
    assert res.table.equals(ref)


def test_shorter_than_one_filter_step_is_refused() -> None:
    on, o, cn, c = _straight(n_odom=4)  # 0.06 s of odometry
    with pytest.raises(StageError, match=r"bag\.mcap: odometry on /odom \(topics\.odom\) spans "
                                         r"0\.060 s, shorter than one filter step \(0\.1 s"):
        estimate_traction(on, o, cn[:1], c[:1], _cfg(), "bag.mcap")


def test_no_commands_is_refused() -> None:
    on, o, _, _ = _straight()
    with pytest.raises(StageError, match=r"bag\.mcap: commands never arrive: no messages on "
                                         r"/cmd_vel \(topics\.cmd\).*--set topics\.cmd="):
        estimate_traction(on, o, np.zeros(0, np.int64), np.zeros((0, 2)), _cfg(), "bag.mcap")


def test_commands_only_outside_the_odometry_span_are_refused() -> None:
    on, o, cn, c = _straight()
    with pytest.raises(StageError, match=r"bag\.mcap: commands never arrive while the robot is "
                                         r"recorded: none of the 3 messages on /cmd_vel"):
        estimate_traction(on, o, on[-1] + cn[:3] + NS, c[:3], _cfg(), "bag.mcap")


def test_no_odometry_and_bad_shapes_are_refused() -> None:
    _, _, cn, c = _straight()
    with pytest.raises(StageError, match=r"no odometry messages on /odom \(topics\.odom\)"):
        estimate_traction(np.zeros(0, np.int64), np.zeros((0, 6)), cn, c, _cfg(), "b")
    with pytest.raises(StageError, match=r"odometry \(/odom\): expected stamps \(N,\) and rows"):
        estimate_traction(cn, c, cn, c, _cfg(), "b")
