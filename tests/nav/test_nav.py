"""Closed-loop navigation: rollout dynamics, the loop, avoidance, determinism, inputs, outputs.

Small worlds built here (flat asphalt, 0.1 m cells) and few rollouts where the property does not
need 1024; the park (the scenarios, the CLI) is built once per module.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ctl_data.cli import train_app
from ctl_data.errors import CheckpointError, SchemaError
from ctl_data.maps.snapshots import Snapshot
from ctl_data.nav.config import build_nav_config
from ctl_data.nav.loop import run_trial
from ctl_data.nav.models import (
    ConstantTraction,
    EnsembleTraction,
    LocalMap,
    MemberStack,
    OracleTraction,
    Prediction,
    check_inputs,
)
from ctl_data.nav.mppi import Mppi
from ctl_data.nav.results import read_nav
from ctl_data.nav.scenarios import Scenario, line_classes, make_scenarios, ood_indices
from ctl_data.sim.environments import build_world
from ctl_data.sim.options import SimOptions, Topics
from ctl_data.sim.robot import RobotModel, RobotPhysics
from ctl_data.sim.terrain import CLASS_NAMES, cls
from ctl_data.sim.world import Lighting, World
from ctl_data.train.checkpoints import StageCheckpoint, save_stage
from ctl_data.train.config import TrainConfig
from ctl_data.train.ensemble import Normaliser, VectorEnsemble

WHEELS = ((0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20))


pytestmark = pytest.mark.usefixtures("one_thread")


def flat_world(size: float = 24.0, res: float = 0.1, terrain: str = "asphalt") -> World:
    n = int(round(size / res))
    half = (n - 1) * res / 2
    z = np.zeros((n, n), np.float32)
    return World(env="flat", resolution=res, origin=(-half, -half), ground=z, surface=z,
                 classes=np.full((n, n), cls(terrain), np.uint8),
                 albedo=np.full((n, n, 3), 0.4, np.float32), allowed=np.ones((n, n), bool),
                 lighting=Lighting(), start=(0.0, 0.0, 0.0))


def small_cfg(*extra: str):  # type: ignore[no-untyped-def]
    return build_nav_config(["nav.mppi.rollouts=128", "nav.mppi.horizon=20", *extra])


def scenario(start: tuple[float, float, float], goal: tuple[float, float],
             limit: float = 30.0) -> Scenario:
    d = math.hypot(goal[0] - start[0], goal[1] - start[1])
    return Scenario(0, start, goal, d, d, 0.0, 0.0, limit)


class Scripted:
    """A traction model that replays given traction, one row per rollout step."""

    name, needs_map = "scripted", False

    def __init__(self, xi: np.ndarray) -> None:
        self.xi, self.t = torch.from_numpy(xi.astype(np.float32)), 0
        self.layers: list[str] = []

    def set_map(self, local: LocalMap) -> None:
        del local

    def predict(self, wx: torch.Tensor, wy: torch.Tensor, velocity: torch.Tensor,
                command: torch.Tensor) -> Prediction:
        mu = self.xi[self.t].expand(wx.shape[0], 2)
        self.t += 1
        return Prediction(mu, torch.zeros_like(mu), torch.zeros(wx.shape[0]),
                          torch.zeros_like(mu))

    def risk(self, s2: torch.Tensor, unseen: torch.Tensor, s2_epi: torch.Tensor
             ) -> torch.Tensor:
        return s2.sum(-1)


def test_rollout_is_eq1_of_the_simulated_robot() -> None:
    # The simulator's robot without actuator lag at the rollout's dt: its path is Eq. 1 with its
    # own true traction; the controller's rollout with that traction must give the same path.
    world = flat_world(terrain="lawn")  # noisy traction: every step differs
    robot = RobotModel(wheel_offsets=WHEELS, tau_v=1e-12, tau_w=1e-12)
    phys = RobotPhysics(world, robot, (1.0, -2.0, 0.3), np.random.default_rng(0), 0.1)
    rng = np.random.default_rng(1)
    u = np.stack([rng.uniform(0.0, 1.0, 30), rng.uniform(-0.5, 0.5, 30)], 1)
    poses, xi = [], []
    for t in range(30):
        poses.append((phys.x, phys.y, phys.yaw))
        st = phys.step((float(u[t, 0]), float(u[t, 1])))
        xi.append((st.xi_x, st.xi_z))
    poses.append((phys.x, phys.y, phys.yaw))
    cfg = build_nav_config(["nav.mppi.rollouts=2", "nav.mppi.horizon=30"])
    mppi = Mppi(Scripted(np.array(xi)), cfg.mppi, cfg.cost, (0, 1), (-0.5, 0.5), WHEELS, 0)
    controls = torch.from_numpy(u.astype(np.float32))[None]
    ro = mppi.rollout((1.0, -2.0, 0.3, 0.0, 0.0), controls)
    want = np.array(poses)
    np.testing.assert_allclose(ro.pos[:, 0].numpy(), want[:, :2], atol=2e-5)
    assert abs(np.ptp(np.array(xi)[:, 0])) > 0.01  # the traction did vary


def test_member_stack_equals_the_ensemble() -> None:
    torch.manual_seed(0)
    ens = VectorEnsemble(18, 2, [16, 32, 32, 16], 5)
    x = torch.randn(300, 18)
    with torch.no_grad():
        mu, s2 = ens(x)
    fmu, fs2 = MemberStack(ens)(x)
    torch.testing.assert_close(fmu, mu)
    torch.testing.assert_close(fs2, s2)


def test_local_map_lookup_is_the_snapshot_lookup() -> None:
    rng = np.random.default_rng(0)
    layers = {n: rng.normal(size=(8, 8)).astype(np.float32) for n in ("geo_trav", "feat_0")}
    valid = np.ones((8, 8), np.float32)
    valid[2, 3] = 0.0
    layers["feat_0"][5, 5] = np.nan
    layers["is_valid"] = valid
    snap = Snapshot(0, 1.0, -2.0, 0.25, 8, 8, layers)
    lm = LocalMap(snap, ["geo_trav", "feat_0"])
    x = rng.uniform(-0.5, 2.5, 500)
    y = rng.uniform(-3.5, -0.5, 500)
    vals, seen = lm.lookup(torch.from_numpy(x), torch.from_numpy(y))
    want_valid = (snap.lookup("is_valid", x, y) > 0.5) & np.isfinite(snap.lookup("feat_0", x, y))
    np.testing.assert_array_equal(seen.numpy(), want_valid)
    ok = want_valid
    np.testing.assert_array_equal(vals[0].numpy()[ok], snap.lookup("geo_trav", x, y)[ok])
    np.testing.assert_array_equal(vals[1].numpy()[ok], snap.lookup("feat_0", x, y)[ok])


def test_oracle_reaches_a_goal_on_flat_asphalt() -> None:
    world = flat_world()
    robot = RobotModel(wheel_offsets=WHEELS)
    cfg = small_cfg()
    sc = scenario((-4.0, -1.0, 0.0), (3.0, 2.0))
    log = run_trial(world, robot, SimOptions(), Topics(), sc, OracleTraction(world, 0.3), cfg, 3)
    assert log.reached_at is not None
    assert math.hypot(log.x[-1] - 3.0, log.y[-1] - 2.0) <= cfg.scenario.goal_radius
    straight = math.hypot(7.0, 3.0)
    length = float(np.hypot(np.diff(log.x), np.diff(log.y)).sum())
    assert straight - cfg.scenario.goal_radius <= length < 1.3 * straight


def test_a_trial_is_deterministic_in_its_seed() -> None:
    world = flat_world(terrain="lawn")
    robot = RobotModel(wheel_offsets=WHEELS)
    cfg = small_cfg("nav.mppi.rollouts=32")
    sc = scenario((0.0, 0.0, 0.5), (4.0, 3.0), limit=2.0)
    runs = [run_trial(world, robot, SimOptions(), Topics(), sc, ConstantTraction(), cfg, s)
            for s in (7, 7, 8)]
    assert runs[0].x == runs[1].x
    assert runs[0].u == runs[1].u
    assert runs[0].xi_x == runs[1].xi_x
    assert runs[0].x != runs[2].x


# -- a model built to be unsure about one region ------------------------------------------------

def unsure_checkpoint(folder: Path, v_columns: list[str] | None = None,
                      dataset: str = "") -> StageCheckpoint:
    """An ensemble over phi = feat_0 at the four wheels and v: the members agree (mu = 1) where
    feat_0 = 0 and disagree by 3 (m - 2) sum(feat_0) where it is 1: s2_epi = 18 sum^2."""
    v_columns = v_columns or ["vx", "wz"]
    d = 4 + len(v_columns)
    ens = VectorEnsemble(d, 2, [1], members=5)
    with torch.no_grad():
        for p in ens.parameters():
            p.zero_()
        ens.weights[0][:, :4, 0] = 1.0  # h = sum of feat_0 under the wheels (>= 0)
        for m in range(5):
            ens.w_mu[m, 0, :] = 3.0 * (m - 2)
        ens.b_var.fill_(-12.0)  # aleatoric ~ 0
    norm = Normaliser(np.zeros(d, np.float32), np.ones(d, np.float32),
                      np.ones(2, np.float32), np.ones(2, np.float32))
    meta = {"method": "proposed", "seed": 0, "stage": 1, "env": "d1", "parent": None,
            "config": TrainConfig(ensemble={"hidden": [1]}).to_dict(),  # type: ignore[arg-type]
            "columns": {"phi_columns": [f"phi_{w}_feat_0" for w in ("fl", "fr", "rl", "rr")],
                        "v_columns": v_columns, "label_columns": ["xi_x", "xi_z"]},
            "normalisation": norm.to_dict(), "normalised_at": "d1",
            "velocity_limits": {"low": [0.0] * len(v_columns), "high": [1.0] * len(v_columns)},
            "test_nll": {"d1": None}, "dataset": {"path": dataset}}
    save_stage(folder, meta, ens, None, {}, None)
    from ctl_data.train.checkpoints import load_stage

    return load_stage(folder)


class FixedMap:
    """A map source that always shows the same snapshot (feat_0 = 1 on a disc)."""

    def __init__(self, centre: tuple[float, float], radius: float) -> None:
        n, res = 96, 0.25
        xs = (np.arange(n) - (n - 1) / 2) * res
        gx, gy = np.meshgrid(xs, xs)
        disc = (np.hypot(gx - centre[0], gy - centre[1]) < radius).astype(np.float32)
        self.snap = Snapshot(0, 0.0, 0.0, res, n, n,
                             {"is_valid": np.ones((n, n), np.float32), "feat_0": disc})

    def observe(self, tick: int, ns: int, true_pose: tuple[float, ...],
                odom_T_base: np.ndarray) -> None:
        del tick, ns, true_pose, odom_T_base

    def local(self, ns: int, x: float, y: float, size: float) -> Snapshot:
        return self.snap


def test_high_variance_region_is_driven_around(tmp_path: Path) -> None:
    world = flat_world()
    robot = RobotModel(wheel_offsets=WHEELS)
    model = EnsembleTraction(unsure_checkpoint(tmp_path / "ck"), "unsure")
    centre, radius = (0.0, 0.4), 1.0  # off the straight line: a side to pass on
    sc = scenario((-3.5, 0.0, 0.0), (3.5, 0.0))

    def closest(log_x: list[float], log_y: list[float]) -> float:
        return float(np.min(np.hypot(np.asarray(log_x) - centre[0],
                                     np.asarray(log_y) - centre[1])))

    cfg = small_cfg("nav.mppi.horizon=30")
    log = run_trial(world, robot, SimOptions(), Topics(), sc, model, cfg, 0,
                    lambda: FixedMap(centre, radius))
    assert log.reached_at is not None
    assert closest(log.x, log.y) > radius  # went around the region
    # the same model with the variance term off drives through it
    blind = small_cfg("nav.mppi.horizon=30", "nav.cost.w_variance=0")
    log2 = run_trial(world, robot, SimOptions(), Topics(), sc, model, blind, 0,
                     lambda: FixedMap(centre, radius))
    assert closest(log2.x, log2.y) < radius


def test_inputs_a_rollout_cannot_give_are_refused(tmp_path: Path) -> None:
    check_inputs(["vx", "wz"], "ck", False)
    check_inputs(["v_cmd", "w_cmd"], "ck", False)
    check_inputs(["vx", "wz", "v_cmd", "w_cmd"], "ck", True)
    with pytest.raises(CheckpointError, match=r"ck: trained on the measured velocity beside the "
                       r"command \(vx with v_cmd, wz with w_cmd\).*allow_velocity_ratio"):
        check_inputs(["vx", "wz", "v_cmd", "w_cmd"], "ck", False)
    with pytest.raises(CheckpointError, match=r"state input\(s\) slope cannot be given"):
        check_inputs(["vx", "slope"], "ck", False)
    ck = unsure_checkpoint(tmp_path / "four", ["vx", "wz", "v_cmd", "w_cmd"])
    r = CliRunner().invoke(train_app, ["navigate", str(ck.folder), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1
    assert "allow_velocity_ratio" in lines[0]
    assert not (tmp_path / "o").exists()


def test_a_checkpoint_without_its_dataset_is_refused(tmp_path: Path) -> None:
    ck = unsure_checkpoint(tmp_path / "ck", dataset=str(tmp_path / "gone"))
    r = CliRunner().invoke(train_app, ["navigate", str(ck.folder), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1
    assert f"error: {ck.folder}: its dataset {tmp_path / 'gone'}" in r.output


# -- the park: scenarios and the command end to end -------------------------------------------

@pytest.fixture(scope="module")
def park() -> World:
    return build_world("park", 0)


def test_scenarios_cross_grass_between_asphalt_ends(park: World) -> None:
    cfg = build_nav_config().scenario
    scs = make_scenarios(park, cfg, 4, seed=3)
    assert scs == make_scenarios(park, cfg, 4, seed=3)
    assert len({sc.start for sc in scs}) == 4
    ood = ood_indices(cfg.ood_classes)
    for sc in scs:
        ends = park.class_at(np.array([sc.start[0], sc.goal[0]]),
                             np.array([sc.start[1], sc.goal[1]]))
        assert [CLASS_NAMES[c] for c in ends] == ["asphalt", "asphalt"]
        classes, length = line_classes(park, np.array(sc.start[:2]), np.array(sc.goal))
        assert np.isin(classes, ood).mean() * length >= cfg.min_grass
        assert sc.depth_m >= cfg.min_depth
        assert cfg.arc_min <= sc.route_m <= cfg.arc_max


def test_navigate_writes_nav_json_and_md(tmp_path: Path) -> None:
    args = ["navigate", "--trials", "1", "--seed", "1", "--set", "nav.mppi.rollouts=48",
            "--set", "nav.mppi.horizon=15", "--set", "nav.scenario.arc_min=8",
            "--set", "nav.scenario.arc_max=12", "--set", "nav.scenario.min_grass=0.5",
            "--set", "nav.scenario.min_depth=0.2", "--set", "nav.scenario.time_per_m=1.5"]
    out = tmp_path / "nav"
    r = CliRunner().invoke(train_app, [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert str(out / "nav.json") in r.output.splitlines()
    doc = read_nav(out / "nav.json")
    assert [m.name for m in doc.methods] == ["oracle", "constant"]
    assert all(m.summary.trials == 1 and len(m.trials[0].path) > 2 for m in doc.methods)
    assert doc.scenarios[0]["index"] == 0
    assert doc.config["mppi"]["rollouts"] == 48
    md = (out / "nav.md").read_text()
    assert "## Table IV" in md
    assert "![oracle](nav_oracle.png)" in md
    assert (out / "nav_oracle.png").stat().st_size > 1000
    r = CliRunner().invoke(train_app, [*args, "--out", str(out)])
    assert r.exit_code == 1
    assert "already exists (use --overwrite" in r.output
    raw = json.loads((out / "nav.json").read_text())
    raw["format_version"] = "2.0"
    (out / "nav.json").write_text(json.dumps(raw))
    with pytest.raises(SchemaError, match=r"navigation results format v2.0, this ctl reads "
                       r"v1.2"):
        read_nav(out / "nav.json")


# -- the fused rollout, the relative variance and the unseen price ------------------------------

def random_map(n: int = 12, res: float = 0.25) -> LocalMap:
    rng = np.random.default_rng(4)
    layers = {k: rng.normal(size=(n, n)).astype(np.float32)
              for k in ("geo_trav", "feat_0", "feat_1")}
    layers["is_valid"] = (rng.uniform(size=(n, n)) > 0.2).astype(np.float32)
    layers["feat_1"][3, 4] = np.nan  # seen by is_valid, but a layer is missing there
    return LocalMap(Snapshot(0, 0.4, -0.3, res, n, n, layers), ["geo_trav", "feat_0", "feat_1"])


def random_ensemble_checkpoint(v_columns: list[str]) -> StageCheckpoint:
    torch.manual_seed(3)
    phi = [f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr")
           for layer in ("geo_trav", "feat_0", "feat_1")]
    d = len(phi) + len(v_columns)
    ens = VectorEnsemble(d, 2, [16, 32, 32, 16], 5)
    rng = np.random.default_rng(5)
    norm = Normaliser(rng.normal(size=d).astype(np.float32),
                      rng.uniform(0.5, 2, d).astype(np.float32),
                      np.array([0.9, 0.8], np.float32), np.array([0.1, 0.2], np.float32))
    meta = {"columns": {"phi_columns": phi, "v_columns": v_columns,
                        "label_columns": ["xi_x", "xi_z"]}}
    return StageCheckpoint(Path("random"), meta, TrainConfig(), norm, ens, None, {})


@pytest.mark.parametrize("v_columns", [["vx", "wz"], ["wz", "v_cmd", "vx", "w_cmd"], []])
def test_fused_rollout_equals_the_generic_one(v_columns: list[str]) -> None:
    model = EnsembleTraction(random_ensemble_checkpoint(v_columns), "m", allow_ratio=True,
                             s2_ref=0.7, unit="epistemic")
    model.set_map(random_map())  # 3 m square: many rollouts leave it (unseen border)
    cfg = build_nav_config(["nav.mppi.rollouts=64", "nav.mppi.horizon=20",
                            "nav.cost.unseen=0.5"])
    mppi = Mppi(model, cfg.mppi, cfg.cost, (0, 1), (-0.5, 0.5), WHEELS, 0)
    controls = mppi.sample()
    state = (0.3, -0.2, 0.4, 0.5, 0.1)
    fused, generic = mppi.rollout(state, controls), mppi.rollout_generic(state, controls)
    for name in ("pos", "mu", "s2", "unseen", "s2_epi"):
        torch.testing.assert_close(getattr(fused, name), getattr(generic, name),
                                   atol=2e-5, rtol=1e-5)
    assert bool((generic.unseen == 0).any())
    assert bool((generic.unseen >= 0.5).any())
    torch.testing.assert_close(mppi.costs(fused, (2.0, 1.0))[0],
                               mppi.costs(generic, (2.0, 1.0))[0], atol=1e-3, rtol=1e-5)


def test_unseen_cells_are_priced_as_the_most_uncertain_seen_cell(tmp_path: Path) -> None:
    model = EnsembleTraction(unsure_checkpoint(tmp_path / "ck"), "unsure", s2_ref=2.0,
                             unit="relative")
    n = 8
    feat = np.zeros((n, n), np.float32)
    feat[2, 2] = 1.0  # the one uncertain seen cell: s2 = 18 * 4^2 per axis on all four wheels
    valid = np.ones((n, n), np.float32)
    valid[5:, 5:] = 0.0
    model.set_map(LocalMap(Snapshot(0, 0.0, 0.0, 1.0, n, n,
                                    {"is_valid": valid, "feat_0": feat}), ["feat_0"]))
    assert model.unseen_r == pytest.approx(2 * 18 * 16 / 2.0, rel=1e-4)
    top = int(model.cell_r.argmax())  # where the map scores it: the centre of cell (2, 2)
    np.testing.assert_allclose(model.cell_xy[top], [2 + 0.5 - 4, 2 + 0.5 - 4])
    assert len(model.cell_r) == n * n - 9

    def at(x: float, y: float) -> tuple[float, float]:
        wx, wy = torch.full((1, 4), x), torch.full((1, 4), y)
        p = model.predict(wx, wy, torch.zeros(1, 2), torch.zeros(1, 2))
        return float(model.risk(p.s2, p.unseen, p.s2_epi)[0]), float(p.unseen[0])

    r_seen, f_seen = at(-3.5, -3.5)  # a certain seen cell (feat_0 = 0)
    assert f_seen == 0.0
    assert r_seen < 1e-3
    r_unseen, f_unseen = at(1.5, 1.5)  # unseen: at least as uncertain as cell (2, 2)
    assert f_unseen == 1.0
    assert r_unseen == pytest.approx(model.unseen_r, rel=1e-4)
    r_out, _ = at(40.0, 0.0)  # outside the map: unseen too
    assert r_out == pytest.approx(model.unseen_r, rel=1e-4)


def test_reference_variance_is_a_quantile_of_the_models_own_predictions(tmp_path: Path
                                                                        ) -> None:
    import pyarrow as pa

    from ctl_data.nav.methods import reference_s2

    ck = unsure_checkpoint(tmp_path / "ck")
    model = EnsembleTraction(ck, "unsure")
    feat = np.array([0.0, 0.25, 0.5, 1.0], np.float32)  # feat_0 on all four wheels

    class Samples:
        path, envs = tmp_path, ["d1"]

        def split(self, env: str, split: str, columns: list[str]) -> pa.Table:
            assert (env, split) == ("d1", "train")
            cols = {c: feat if c.startswith("phi_") else np.zeros(4, np.float32)
                    for c in columns}
            return pa.table(cols)

    cfg = build_nav_config(["nav.cost.reference_quantile=0.5"])
    ref = reference_s2(model, ck, Samples(), cfg)
    s2 = 2 * 18 * (4 * feat) ** 2  # epistemic of both axes (aleatoric ~ 6e-6)
    assert ref["s2_ref"] == pytest.approx(float(np.quantile(s2, 0.5)), rel=1e-3)
    assert ref["samples"] == 4
    with pytest.raises(CheckpointError, match=r"nav.cost.reference_env 'd9' is not an "
                       r"environment of the dataset \(it has: d1\)"):
        reference_s2(model, ck, Samples(), build_nav_config(["nav.cost.reference_env=d9"]))


def test_variance_units_divide_by_tau_or_the_reference(tmp_path: Path) -> None:
    ck = unsure_checkpoint(tmp_path / "ck")
    feat = np.zeros((4, 4), np.float32)
    feat[1, 1] = 1.0
    snap = Snapshot(0, 0.0, 0.0, 1.0, 4, 4, {"is_valid": np.ones((4, 4), np.float32),
                                             "feat_0": feat})
    r = {}
    for unit in ("tau", "epistemic", "relative"):
        m = EnsembleTraction(ck, unit, s2_ref=3.0, unit=unit, tau=2.0)
        m.set_map(LocalMap(snap, ["feat_0"]))
        r[unit] = float(m.cell_r.max())
    # four wheels on the cell: s2_epi = 18 * 4^2 = 288 per axis, aleatoric ~ 6e-6
    assert r["epistemic"] == pytest.approx(288 / 2.0, rel=1e-4)
    assert r["tau"] == pytest.approx(288 / 2.0, rel=1e-4)
    assert r["relative"] == pytest.approx(2 * 288 / 3.0, rel=1e-4)
    assert EnsembleTraction(ck, "default").tau == 1.5  # the checkpoint's train.method.tau
    with pytest.raises(CheckpointError, match=r"nav.cost.variance 'raw': expected one of"):
        EnsembleTraction(ck, "bad", unit="raw")


def test_trials_on_the_pool_equal_trials_in_process(tmp_path: Path) -> None:
    args = ["navigate", "--trials", "2", "--seed", "1", "--set", "nav.mppi.rollouts=32",
            "--set", "nav.mppi.horizon=10", "--set", "nav.scenario.arc_min=8",
            "--set", "nav.scenario.arc_max=12", "--set", "nav.scenario.min_grass=0.5",
            "--set", "nav.scenario.min_depth=0.2", "--set", "nav.scenario.time_per_m=0.8"]
    docs = []
    for name, extra in (("inline", []), ("pool", ["--workers", "2"])):
        r = CliRunner().invoke(train_app, [*args, *extra, "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        doc = json.loads((tmp_path / name / "nav.json").read_text())
        docs.append({k: v for k, v in doc.items() if k != "timing"})
    assert docs[0] == docs[1]
    assert [row["group"] for row in docs[0]["table"]] == ["oracle", "constant"]
    assert docs[0]["table"][0]["goal"]["n"] == 2


def test_the_map_moments_of_a_trial_are_pictured(tmp_path: Path) -> None:
    from ctl_data.nav.jobs import MomentRecorder
    from ctl_data.nav.report import render_moments
    from ctl_data.nav.results import summarise, trial_result

    world = flat_world()
    model = EnsembleTraction(unsure_checkpoint(tmp_path / "ck"), "unsure")
    sc = scenario((-3.5, 0.0, 0.0), (3.5, 0.0))
    rec = MomentRecorder()
    cfg = small_cfg("nav.mppi.horizon=20")
    log = run_trial(world, RobotModel(wheel_offsets=WHEELS), SimOptions(), Topics(), sc, model,
                    cfg, 0, lambda: FixedMap((0.0, 0.4), 1.0), observer=rec)
    moments = rec.pick(3)
    assert len(moments) == 3
    assert moments[0].t < moments[1].t < moments[2].t
    assert moments[0].mu.shape == (len(moments[0].r), 2)
    # the disc of feat_0 = 1 is where the members disagree: its cells carry the largest r
    dist = np.hypot(moments[0].cell_xy[:, 0], moments[0].cell_xy[:, 1] - 0.4)
    assert moments[0].r[dist < 0.9].min() > 100 * moments[0].r[dist > 1.1].max()
    tr = trial_result(log, sc, np.array([], int))
    from ctl_data.nav.results import MethodResult

    m = MethodResult(name="unsure", kind="model", info={}, trials=[tr], summary=summarise([tr]))
    render_moments(tmp_path / "m.png", m, moments, [sc], cfg)
    assert (tmp_path / "m.png").stat().st_size > 5000
