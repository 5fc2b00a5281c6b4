"""Seeded generator of robot runs for the traction tests: Eq. 1 with known traction."""

from __future__ import annotations

import numpy as np

NS = 1_000_000_000


def unicycle_run(
    seed: int = 0,
    duration: float = 120.0,
    seg_s: float = 20.0,
    odom_hz: float = 50.0,
    cmd_hz: float = 10.0,
    noise: tuple[float, float, float, float] = (0.01, 0.005, 0.02, 0.02),
    lag: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Paper Eq. 1 with piecewise-constant true traction (no actuator lag unless ``lag``).

    Commands change every second (v in [0.3, 1] m/s, w in [-0.5, 0.5] rad/s), published at
    ``cmd_hz``; the robot moves at ``xi * command`` (through first-order lags of ``lag`` s, if
    given) integrated at 1 kHz; odometry (pose and body twist with Gaussian noise: position,
    yaw, vx, wz std) at ``odom_hz``.
    """
    rng = np.random.default_rng(seed)
    fine = 1000.0
    t = np.arange(0, round(duration * fine)) / fine
    nseg = int(np.ceil(duration / seg_s))
    seg_x, seg_z = rng.uniform(0.5, 1.1, nseg), rng.uniform(0.4, 1.0, nseg)
    seg = (t // seg_s).astype(int)
    cmd_t = np.arange(0, round(duration * cmd_hz)) / cmd_hz
    nh = int(np.ceil(duration))
    hold = (cmd_t // 1.0).astype(int)
    cmd = np.stack([rng.uniform(0.3, 1.0, nh)[hold], rng.uniform(-0.5, 0.5, nh)[hold]], axis=1)
    k = np.searchsorted(cmd_t, t, side="right") - 1
    held = cmd[k]
    if any(lag):
        from scipy.signal import lfilter

        for i, tau in enumerate(lag):
            a = np.exp(-1 / (fine * tau))
            held[:, i] = lfilter([1 - a], [1, -a], held[:, i])
    v, w = seg_x[seg] * held[:, 0], seg_z[seg] * held[:, 1]
    psi = np.concatenate([[0.0], np.cumsum(w[:-1]) / fine])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(psi[:-1])) / fine])
    y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(psi[:-1])) / fine])
    o = np.arange(0, len(t), int(fine / odom_hz))
    n = len(o)
    sp, sy, sv, sw = noise
    odom = np.stack([
        x[o] + rng.normal(0, sp, n), y[o] + rng.normal(0, sp, n),
        np.angle(np.exp(1j * (psi[o] + rng.normal(0, sy, n)))),
        v[o] + rng.normal(0, sv, n), np.zeros(n), w[o] + rng.normal(0, sw, n),
    ], axis=1)
    truth = {"seg_x": seg_x, "seg_z": seg_z, "seg_s": np.array(seg_s), "t": t[o],
             "xi_x": seg_x[seg[o]], "xi_z": seg_z[seg[o]]}
    return (np.round(t[o] * NS).astype(np.int64), odom,
            np.round(cmd_t * NS).astype(np.int64), cmd, truth)




def segment_errors(table_df: object, truth: dict[str, np.ndarray]) -> tuple[list, list]:
    d = table_df
    seg_s = float(truth["seg_s"])
    t = d.stamp.to_numpy() / NS  # type: ignore[attr-defined]
    seg = (t // seg_s).astype(int)
    inner = (t % seg_s > 0.5) & (t % seg_s < seg_s - 0.5)  # the smoother smears each step
    ex, ez = [], []
    for s in range(len(truth["seg_x"])):
        m = (seg == s) & inner
        turning = m & (np.abs(d.w_cmd.to_numpy()) >= 0.1)  # type: ignore[attr-defined]
        ex.append(d.xi_x.to_numpy()[m].mean() - truth["seg_x"][s])  # type: ignore[attr-defined]
        ez.append(d.xi_z.to_numpy()[turning].mean() - truth["seg_z"][s])  # type: ignore
    return ex, ez


