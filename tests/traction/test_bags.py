"""Traction through real bags: a written test bag through `ctl-data extract`, the Husky bag."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from ctl_data.tables import read_table
from tests.traction.runs import NS, segment_errors, unicycle_run


# -- through a bag -----------------------------------------------------------------------------
def _write_bag(path: Path, on: np.ndarray, o: np.ndarray, cn: np.ndarray, c: np.ndarray,
               truth: dict[str, np.ndarray]) -> None:
    from ctl_data.bags.writer import McapBagWriter
    from ctl_data.sim.messages import MessageFactory

    epoch = 1_700_000_000 * NS
    var6 = (1e-4,) * 6
    with McapBagWriter(path) as bag:
        mf = MessageFactory(bag.types)
        bag.add_topic("/odom", "nav_msgs/msg/Odometry")
        bag.add_topic("/cmd_vel", "geometry_msgs/msg/Twist")
        bag.add_topic("/sim/traction", "geometry_msgs/msg/Vector3Stamped")
        events = [(int(t), 0, i) for i, t in enumerate(on)] + [(int(t), 1, i)
                                                              for i, t in enumerate(cn)]
        for t, kind, i in sorted(events):
            ns = epoch + t
            if kind == 1:
                bag.write("/cmd_vel", ns, mf.twist(*c[i]))
                continue
            x, y, yaw, vx, vy, wz = o[i]
            m = np.eye(4)
            m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            m[:2, 3] = x, y
            bag.write("/odom", ns, mf.odometry(ns, "odom", "base_link", m,
                                                (vx, vy, 0, 0, 0, wz), var6, var6))
            bag.write("/sim/traction", ns, mf.vector3_stamped(ns, "base_link", truth["xi_x"][i],
                                                             truth["xi_z"][i], 0.0))


def test_piecewise_constant_traction_bag_through_extract(tmp_path: Path) -> None:
    """The issue's test bag: piecewise-constant true traction, no lag, written as a real MCAP
    and run through `ctl-data extract`; per-segment means of the smoothed label vs truth."""
    from ctl_data.cli import data_app

    on, o, cn, c, truth = unicycle_run(seed=5)
    bag = tmp_path / "piecewise.mcap"
    _write_bag(bag, on, o, cn, c, truth)
    out = tmp_path / "out"
    res = CliRunner().invoke(data_app, [
        "extract", str(bag), "--pipeline", "sim", "--out", str(out), "--stages", "traction",
        "--quiet", "--set", "traction.actuator_tau_v=0", "--set", "traction.actuator_tau_w=0",
    ])
    assert res.exit_code == 0, res.output
    d = read_table(out / "states.parquet", "states").to_pandas()
    d["stamp"] -= 1_700_000_000 * NS
    ex, ez = segment_errors(d, truth)
    assert np.max(np.abs(ex)) < 0.02, ex
    assert np.max(np.abs(ez)) < 0.04, ez
    assert (out / "manifest.json").exists()


# -- real files --------------------------------------------------------------------------------
def test_real_husky_bag_info_and_missing_command_topic(husky_bag: Path, tmp_path: Path) -> None:
    from ctl_data.cli import data_app

    runner = CliRunner()
    info = runner.invoke(data_app, ["info", str(husky_bag)])
    assert info.exit_code == 0, info.output
    assert "/husky_velocity_controller/odom" in info.output
    out = tmp_path / "out"
    res = runner.invoke(data_app, [
        "extract", str(husky_bag), "--pipeline", "sim", "--out", str(out),
        "--stages", "traction", "--set", "topics.odom=/husky_velocity_controller/odom",
    ])
    assert res.exit_code == 1
    text = res.output + (res.stderr if res.stderr_bytes is not None else "")
    assert "error:" in text
    assert "topics.cmd" in text
    assert "'/cmd_vel' is not in the bag" in text
    assert "--set topics.cmd=" in text
    assert "/husky_velocity_controller/odom" in text
    assert not (out / "states.parquet").exists()
    assert not (out / "manifest.json").exists()

