"""Traction stage: accuracy against the simulator's true traction, and EKF + smoother speed.

    python -m bench.bench_traction                 # 120 s bags of the five environments
    python -m bench.bench_traction --seconds 60 --envs park sand --set traction.q=[...]

Accuracy: for each environment a simulated bag (kept in ``bench/_data``; see :func:`sim_bag`), the
traction stage on its ``/odom`` and ``/cmd_vel`` with the ``sim`` pipeline, scored against
``/sim/traction`` (geometry_msgs/Vector3Stamped, x = xi_x, y = xi_z) at each state stamp, over
states with |v_cmd| >= 0.2 (xi_x) and |w_cmd| >= 0.1 (xi_z). Reported: RMSE of the smoothed
label and of the filter, and how much the smoother gains; also the released code's defaults
(method.md section 1) for comparison.

Speed: ``estimate_traction`` on a 10-minute generated recording (50 Hz odometry, 10 Hz
commands -> 6000 filter steps), best of 5, one core; split into EKF and smoother; also filterpy's
own generic ``update`` for comparison.

Writes ``bench/results/traction.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: before numpy loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from ctl_data.bags import decode as dec
from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim import SimOptions, record
from ctl_data.traction import estimate_traction
from ctl_data.traction.estimator import _prepare
from ctl_data.traction.filter import rts_smooth, run_ekf

ROOT = Path(__file__).resolve().parent.parent

DATA = ROOT / "bench" / "_data"
RESULTS = ROOT / "bench" / "results"
ENVS = ["park", "gravel", "sand", "bikepath", "forest"]
TRUTH_TOPIC = "/sim/traction"
# The released code: its Q/R, no actuator lag, the random walk after the motion step.
RELEASED = {"traction.q": [0.05] * 5 + [0.3, 0.3], "traction.r": [0.05] * 5,
            "traction.p0": [0.01] * 5 + [1.0, 1.0], "traction.r_xi": 10.0,
            "traction.actuator_tau_v": 0.0, "traction.actuator_tau_w": 0.0,
            "traction.walk_before_motion": False}
# Ablations of the shipped config: one change each.
ABLATIONS = {
    "shipped_no_lag_model": {"traction.actuator_tau_v": 0.0, "traction.actuator_tau_w": 0.0},
    "shipped_walk_after": {"traction.walk_before_motion": False},
    "shipped_zero_innov_rows": {"traction.zero_innovation_rows": True},
    "released_qr_with_lag": {k: v for k, v in RELEASED.items() if k.endswith((".q", ".r"))},
}


# -- data -----------------------------------------------------------------------------------------
def sim_bag(env: str, seconds: float, seed: int, full: bool = False) -> Path:
    """A simulated bag of ``env`` (written once, then reused).

    ``full``: ``ctl-data simulate`` itself (camera and point cloud at 10 Hz). Default: the same
    recording code (``ctl_data.sim.record``: same world, physics, driver, odometry noise and
    topics) with the camera rendered only once, because rendering is all the cost and the
    traction stage reads only /odom, /cmd_vel and /sim/traction. Checked: for park and gravel
    (seed 0, 120 s) those three topics are bit-identical to the ``ctl-data simulate`` bags
    (``--bags`` scores such bags directly).
    """
    tag = "full" if full else "nocam"
    path = DATA / f"traction_{env}_{int(seconds)}s_seed{seed}_{tag}.mcap"
    if path.exists():
        return path
    DATA.mkdir(parents=True, exist_ok=True)
    if full:
        cmd = [sys.executable, "-m", "ctl_data.cli", "simulate", "--env", env,
               "--duration", str(seconds), "--seed", str(seed), "--out", str(path)]
        subprocess.run(cmd, cwd=ROOT, check=True)
    else:
        record(env, path, seconds, seed=seed, options=SimOptions(camera_every=10**9))
    return path


def read_arrays(bag_path: Path, cfg: PipelineConfig) -> dict[str, np.ndarray]:
    """Odometry, commands and true traction of a bag, cached beside it as .npz."""
    key = hashlib.sha256(str(bag_path.resolve()).encode()).hexdigest()[:8]
    cache = DATA / "traction_arrays" / f"{bag_path.stem}_{key}.npz"
    cache.parent.mkdir(parents=True, exist_ok=True)
    if cache.exists() and cache.stat().st_mtime >= bag_path.stat().st_mtime:
        with np.load(cache) as z:
            return dict(z)
    rows: dict[str, list[Any]] = {k: [] for k in
                                  ("odom_ns", "odom", "cmd_ns", "cmd", "truth_ns", "truth")}
    with open_bag(bag_path) as bag:
        for topic, msgtype, log_ns, msg in bag.messages([cfg.topics.odom, cfg.topics.cmd,
                                                         TRUTH_TOPIC]):
            ns = dec.header_or_log_ns(msg, log_ns)
            if topic == cfg.topics.odom:
                rows["odom_ns"].append(ns)
                rows["odom"].append(dec.odometry_row(msg))
            elif topic == cfg.topics.cmd:
                rows["cmd_ns"].append(ns)
                rows["cmd"].append(dec.twist_row(msg, msgtype))
            else:
                rows["truth_ns"].append(ns)
                rows["truth"].append((msg.vector.x, msg.vector.y))
    out = {k: np.asarray(v, dtype=np.int64 if k.endswith("_ns") else np.float64)
           for k, v in rows.items()}
    np.savez(cache, **out)
    return out


# -- scoring --------------------------------------------------------------------------------------
def score(arrays: dict[str, np.ndarray], cfg: PipelineConfig, source: str) -> dict[str, Any]:
    res = estimate_traction(arrays["odom_ns"], arrays["odom"], arrays["cmd_ns"], arrays["cmd"],
                            cfg, source)
    d = res.table
    stamp = d.column("stamp").to_numpy()
    t_ns, truth = arrays["truth_ns"], arrays["truth"]
    true_x = np.interp(stamp, t_ns, truth[:, 0])
    true_z = np.interp(stamp, t_ns, truth[:, 1])
    out: dict[str, Any] = {"states": len(stamp)}
    for axis, true, cmd_col, bound in (("xi_x", true_x, "v_cmd", 0.2),
                                       ("xi_z", true_z, "w_cmd", 0.1)):
        m = np.abs(d.column(cmd_col).to_numpy()) >= bound
        sm = d.column(axis).to_numpy()[m] - true[m]
        fi = d.column(f"{axis}_filt").to_numpy()[m] - true[m]
        rs, rf = float(np.sqrt(np.mean(sm ** 2))), float(np.sqrt(np.mean(fi ** 2)))
        var = d.column(f"{axis}_var").to_numpy()[m]
        out[axis] = {"n": int(m.sum()), "rmse_smoothed": round(rs, 4),
                     "rmse_filtered": round(rf, 4), "smoother_gain": round(1 - rs / rf, 3),
                     # mean squared error / mean variance: 1 means honest variances
                     "calibration": round(float(np.mean(sm ** 2) / np.mean(var)), 2)}
    return out


# -- speed ----------------------------------------------------------------------------------------
def generated_run(seconds: float = 600.0, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    n = int(seconds * 50)
    t = np.arange(n) / 50.0
    v = np.repeat(rng.uniform(0.3, 1.0, int(seconds) + 1), 50)[:n]
    w = np.repeat(rng.uniform(-0.5, 0.5, int(seconds) + 1), 50)[:n]
    psi = np.cumsum(0.8 * w) / 50.0
    x, y = np.cumsum(0.9 * v * np.cos(psi)) / 50.0, np.cumsum(0.9 * v * np.sin(psi)) / 50.0
    odom = np.stack([x, y, np.angle(np.exp(1j * psi)), 0.9 * v, np.zeros(n), 0.8 * w], axis=1)
    odom += rng.normal(0, 0.01, odom.shape)
    ns = np.round(t * 1e9).astype(np.int64)
    return ns, odom, ns[::5], np.stack([v, w], axis=1)[::5]


def best_of(fn: Any, repeat: int = 5) -> tuple[float, float]:
    """Best wall time and best CPU time (process_time: what one core spent, not counting time
    waiting for a core on a shared machine) of ``repeat`` runs."""
    wall = cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def speed(cfg: PipelineConfig) -> dict[str, Any]:
    on, o, cn, c = generated_run()
    segs, _ = _prepare(on, o, cn, c, cfg, "generated")
    s = segs[0]
    n = len(s.stamp)
    meas = np.concatenate([s.pose, s.body_vel], axis=1)
    obs = np.abs(s.cmd) >= cfg.traction.deadband
    fp = run_ekf(meas, s.actuated, obs, cfg.traction)
    out: dict[str, Any] = {"steps": n, "load_average_1min": round(os.getloadavg()[0], 2),
                           "cpus": os.cpu_count()}
    runs = {
        "total": lambda: estimate_traction(on, o, cn, c, cfg, "generated"),
        "ekf": lambda: run_ekf(meas, s.actuated, obs, cfg.traction),
        "ekf_filterpy_generic_update": lambda: run_ekf(meas, s.actuated, obs, cfg.traction,
                                                       reference=True),
        "smoother": lambda: rts_smooth(fp),
    }
    for clock in ("cpu", "wall"):
        t = {name: best_of(fn)[clock == "cpu"] for name, fn in runs.items()}
        out[clock] = {
            "steps_per_s_total": round(n / t["total"]),
            "steps_per_s_ekf_plus_smoother": round(n / (t["ekf"] + t["smoother"])),
            "steps_per_s_with_filterpy_generic_update": round(
                n / (t["ekf_filterpy_generic_update"] + t["smoother"])),
            "us_per_step_ekf": round(t["ekf"] / n * 1e6, 1),
            "us_per_step_ekf_filterpy_generic_update": round(
                t["ekf_filterpy_generic_update"] / n * 1e6, 1),
            "us_per_step_smoother": round(t["smoother"] / n * 1e6, 1),
            "seconds_for_10_min_bag": round(t["total"], 3),
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="*", default=ENVS)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--no-released", action="store_true",
                    help="skip the released code's config and the ablations")
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--bags", nargs="*", default=[], type=Path,
                    help="score these simulated bags instead (env = first env name in the file "
                    "name), e.g. bags written by `ctl-data simulate`")
    ap.add_argument("--out", type=Path, default=RESULTS / "traction.json")
    ap.add_argument("--full-sim", action="store_true",
                    help="bags from `ctl-data simulate` with the camera (slow to render)")
    args = ap.parse_args()
    cfg = load_pipeline("sim", args.overrides)
    released = load_pipeline("sim", {**RELEASED})
    ablations = {name: load_pipeline("sim", [*args.overrides, *(f"{k}={json.dumps(v)}"
                                                              for k, v in ov.items())])
                 for name, ov in ABLATIONS.items()}
    report: dict[str, Any] = {"pipeline": "sim", "overrides": args.overrides,
                              "shipped": cfg.traction.model_dump(), "accuracy": {}}
    if not args.no_speed:
        report["speed"] = speed(cfg)
    if args.bags:
        todo = [(next((e for e in ENVS if e in b.name), b.stem), b) for b in args.bags]
    else:
        todo = [(env, sim_bag(env, args.seconds, args.seed, args.full_sim)) for env in args.envs]
    report["bags"] = {env: str(bag.relative_to(ROOT) if bag.is_relative_to(ROOT) else bag)
                      for env, bag in todo}
    for env, bag in todo:
        arrays = read_arrays(bag, cfg)
        row = {"shipped": score(arrays, cfg, str(bag))}
        if not args.no_released:
            row["released_code"] = score(arrays, released, str(bag))
            for name, acfg in ablations.items():
                row[name] = score(arrays, acfg, str(bag))
        report["accuracy"][env] = row
    print(f"{'env':<9} {'config':<24} {'xi_x smooth':>11} {'xi_x filt':>9} {'gain':>6} "
          f"{'xi_z smooth':>11} {'xi_z filt':>9} {'gain':>6}")
    for env, rows in report["accuracy"].items():
        for name, r in rows.items():
            x, z = r["xi_x"], r["xi_z"]
            print(f"{env:<9} {name:<24} {x['rmse_smoothed']:>11.4f} {x['rmse_filtered']:>9.4f} "
                  f"{x['smoother_gain']:>6.1%} {z['rmse_smoothed']:>11.4f} "
                  f"{z['rmse_filtered']:>9.4f} {z['smoother_gain']:>6.1%}")
    if "speed" in report:
        print(json.dumps(report["speed"], indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
