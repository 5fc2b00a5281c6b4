"""`ctl-data init-pipeline`: the decisions on small rosbag2 bags written here (MCAP and sqlite3
storage), its file (valid, commented, never overwritten, same bytes twice), and end to end
through the CLI on a simulated bag."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.config import PipelineConfig
from ctl_data.errors import BagError, ConfigError
from ctl_data.init_pipeline import (
    draft_pipeline,
    draft_text,
    init_pipeline,
    render,
    survey_bag,
    twist_frame,
    wheel_offsets_from_tf,
)
from ctl_data.init_pipeline.rendering import _scalar
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SHARED, SimBags

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
T0 = 1_700_000_000 * 10**9
runner = CliRunner()


def _header(ns: int, frame: str) -> Any:
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
        frame_id=frame)


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def _quat(yaw: float = 0.0) -> Any:
    return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                             w=math.cos(yaw / 2))


def odometry(ns: int, frame: str, child: str, pose: tuple[float, float, float],
             twist: tuple[float, float, float]) -> Any:
    x, y, yaw = pose
    vx, vy, wz = twist
    p = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                    orientation=_quat(yaw))
    tw = T["geometry_msgs/msg/Twist"](linear=_vec(vx, vy), angular=_vec(z=wz))
    return T["nav_msgs/msg/Odometry"](
        header=_header(ns, frame), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))


def twist(v: float, w: float) -> Any:
    return T["geometry_msgs/msg/Twist"](linear=_vec(v), angular=_vec(z=w))


def tf(ns: int, *edges: tuple[str, str, float, float]) -> Any:
    return T["tf2_msgs/msg/TFMessage"](transforms=[
        T["geometry_msgs/msg/TransformStamped"](
            header=_header(ns, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=_vec(x, y), rotation=_quat()))
        for parent, child, x, y in edges])


def cloud(ns: int, frame: str) -> Any:
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate("xyz")]
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(ns, frame), height=1, width=1, fields=fields, is_bigendian=False,
        point_step=12, row_step=12, data=np.zeros(12, np.uint8), is_dense=True)


def image(ns: int, frame: str) -> Any:
    return T["sensor_msgs/msg/CompressedImage"](header=_header(ns, frame), format="jpeg",
                                                data=np.zeros(4, np.uint8))


def camera_info(ns: int, frame: str) -> Any:
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(ns, frame), height=2, width=2, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.eye(3).ravel(), r=np.eye(3).ravel(), p=np.zeros(12), binning_x=0,
        binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def drive(seconds: float = 20.0, rate: float = 10.0, v: float = 0.5,
          w: float = 0.2) -> list[tuple[int, tuple[float, float, float], float]]:
    """A circle: (stamp, pose, yaw rate) at ``rate`` Hz."""
    out = []
    for k in range(int(seconds * rate)):
        t = k / rate
        yaw = w * t
        pose = ((v / w) * math.sin(yaw), (v / w) * (1 - math.cos(yaw)), yaw)
        out.append((T0 + int(t * 1e9), pose, w))
    return out


def write_bag(path: Path, messages: list[tuple[str, str, int, Any]],
              storage: StoragePlugin = StoragePlugin.MCAP) -> Path:
    """A rosbag2 folder holding ``messages`` (topic, type, log stamp, message)."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, ns, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS)
            w.write(conns[topic], ns, TS.serialize_cdr(msg, msgtype))
    return path


ODOM, TWIST = "nav_msgs/msg/Odometry", "geometry_msgs/msg/Twist"
TF, CLOUD = "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/PointCloud2"


def robot_bag(path: Path, *, cmd: bool = True, extra_odom: bool = True, parent_twist: bool = False,
              cloud_frame: str | None = "lidar", camera: bool = False,
              storage: StoragePlugin = StoragePlugin.MCAP) -> Path:
    """A robot driving a circle: lidar odometry, wheel odometry, /cmd_vel, tf, a cloud, and a
    colour and a depth camera on request."""
    msgs: list[tuple[str, str, int, Any]] = [
        ("/tf_static", TF, T0, tf(T0, ("base_link", "lidar", 0.2, 0.0),
                                  ("base_link", "camera", 0.3, 0.0)))]
    for ns, pose, w in drive():
        v = 0.5
        msgs.append(("/lio/odometry", ODOM, ns, odometry(ns, "odom", "base_link", pose,
                                                         (v, 0.0, w))))
        if extra_odom:
            tw = (v * math.cos(pose[2]), v * math.sin(pose[2]), w) if parent_twist else (v, 0, w)
            msgs.append(("/wheel/odometry", ODOM, ns + 1000,
                         odometry(ns + 1000, "odom", "base_link", pose, tw)))
        if cmd:
            msgs.append(("/cmd_vel", TWIST, ns, twist(0.55, w)))
            msgs.append(("/joy/cmd_vel", TWIST, ns + 7, twist(0.0, 0.0)))
        msgs.append(("/tf", TF, ns + 2, tf(ns + 2, ("odom", "base_link", pose[0], pose[1]))))
        if cloud_frame is not None:
            msgs.append(("/lidar/points", CLOUD, ns + 3, cloud(ns + 3, cloud_frame)))
        if camera:
            for ns_, topic, frame in ((ns + 4, "/cam/color/image/compressed", "camera"),
                                      (ns + 5, "/cam/depth/image/compressed", "camera")):
                msgs.append((topic, "sensor_msgs/msg/CompressedImage", ns_, image(ns_, frame)))
            msgs.append(("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", ns + 6,
                         camera_info(ns + 6, "camera")))
    return write_bag(path, msgs, storage)


def _draft(bag: Path) -> Any:
    return draft_pipeline(survey_bag(bag), "robot")


def test_twist_command_measured_odometry_and_candidates(tmp_path: Path) -> None:
    d = _draft(robot_bag(tmp_path / "b"))
    assert d.topic("odom") == "/lio/odometry"  # the measured one, before wheel odometry
    assert d.picks["odom"].candidates == ["/wheel/odometry"]
    assert d.topic("cmd") == "/cmd_vel"  # named cmd_vel, before /joy/cmd_vel
    assert "/joy/cmd_vel" in d.picks["cmd"].candidates
    assert d.topic("cloud") == "/lidar/points"
    assert d.topic("image") is None
    assert not d.camera
    assert (d.odom_frame, d.base_frame) == ("odom", "base_link")
    assert d.odom_twist is not None
    assert d.odom_twist.frame == "body"
    assert d.v_limits == (0.0, 0.6)  # commands of 0.55 m/s, rounded out
    assert d.w_limits == (-0.2, 0.2)
    assert {n.key for n in d.notes} == {"robot.wheel_offsets", "robot.height"}


def test_wheel_odometry_is_the_command_without_twist(tmp_path: Path) -> None:
    d = _draft(robot_bag(tmp_path / "b", cmd=False, parent_twist=True))
    assert (d.topic("odom"), d.topic("cmd")) == ("/lio/odometry", "/wheel/odometry")
    assert "wheel odometry" in d.picks["cmd"].why
    assert d.cmd_twist is not None
    assert d.cmd_twist.frame == "parent"
    # limits from the speed along the heading, not the parent-frame x velocity
    assert d.v_limits == (0.0, 0.5)
    s = survey_bag(tmp_path / "b")
    assert "  cmd_twist_frame: parent\n" in render(draft_pipeline(s, "robot"), s)


def test_no_command_says_so_and_leaves_the_key_out(tmp_path: Path) -> None:
    bag = robot_bag(tmp_path / "b", cmd=False, extra_odom=False, cloud_frame=None)
    out = tmp_path / "p.yaml"
    d = init_pipeline(bag, out)
    assert d.topic("cmd") is None
    assert any(n.key == "topics.cmd" and "no command" in n.text for n in d.notes)
    data = yaml.safe_load(out.read_text())
    assert "cmd" not in data["topics"]
    assert data["topics"]["cloud"] is None
    assert "# - topics.cmd: the bag has no command" in out.read_text()
    assert d.v_limits is None  # no commands: the defaults, said so
    assert load_pipeline(out).robot.v_limits == PipelineConfig().robot.v_limits


def test_sensor_frame_outside_the_tree_needs_an_extrinsic(tmp_path: Path) -> None:
    d = _draft(robot_bag(tmp_path / "b", cloud_frame="velodyne"))
    (note,) = [n for n in d.notes if n.key.startswith("extrinsics")]
    assert note.key == "extrinsics.velodyne"
    assert "'velodyne' of /lidar/points" in note.text
    # a world-frame cloud (already registered) is placed by the odometry
    d = _draft(robot_bag(tmp_path / "c", cloud_frame="odom"))
    assert not [n for n in d.notes if n.key.startswith("extrinsics")]


def test_camera_picked_and_written_commented_out(tmp_path: Path) -> None:
    bag = robot_bag(tmp_path / "b", camera=True, storage=StoragePlugin.SQLITE3)
    out = tmp_path / "cam.yaml"
    d = init_pipeline(bag, out)
    assert d.topic("image") == "/cam/color/image/compressed"  # not the depth image
    assert d.picks["image"].candidates == ["/cam/depth/image/compressed"]
    assert d.topic("camera_info") == "/cam/color/camera_info"
    assert d.camera
    text = out.read_text()
    # features need weights and a trained encoder: geometry until the user switches them on
    assert "  # image: /cam/color/image/compressed\n  image: null\n" in text
    assert "  # camera_info: /cam/color/camera_info\n  camera_info: null\n" in text
    cfg = load_pipeline(out)
    assert cfg.topics.image is None
    assert cfg.contacts.layers == ["geo_trav"]
    assert any(n.key == "topics.image" and "ctl-train encoder" in n.text for n in d.notes)


def test_file_valid_commented_deterministic_never_overwritten(tmp_path: Path) -> None:
    bag = robot_bag(tmp_path / "b")
    out = tmp_path / "pipes" / "myrobot.yaml"
    init_pipeline(bag, out)
    text = out.read_text()
    cfg = load_pipeline(out)  # the project's loader: only keys that exist, valid values
    assert cfg.name == "myrobot"
    assert cfg.topics.odom == "/lio/odometry"
    assert cfg.frames.base == "base_link"
    assert cfg.contacts.layers == ["geo_trav"]  # no camera
    assert "# Other candidates: /wheel/odometry [nav_msgs/msg/Odometry]." in text
    assert "#   odom -> base_link  (dynamic, /tf)" in text
    assert "#     base_link -> lidar  (static, /tf_static)" in text
    assert draft_text(bag, "myrobot", str(out))[1] == text  # same bag, same bytes
    with pytest.raises(ConfigError, match=r"myrobot.yaml: already exists; init-pipeline never "
                                          r"overwrites"):
        init_pipeline(bag, out)
    assert out.read_text() == text
    (tmp_path / "a-file").write_text("")
    with pytest.raises(ConfigError, match=r"a-file/p.yaml: cannot write the pipeline"):
        init_pipeline(bag, tmp_path / "a-file" / "p.yaml")
    with pytest.raises(BagError, match=r"nosuch: no such file or folder"):
        init_pipeline(tmp_path / "nosuch", tmp_path / "q.yaml")
    assert not (tmp_path / "q.yaml").exists()


def test_twist_frame_needs_motion_and_a_clear_fit() -> None:
    rows = [(ns / 1e9, *pose, 0.5, 0.0) for ns, pose, _ in drive()]
    assert twist_frame(rows).frame == "body"
    parent = [(t, x, y, yaw, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw))
              for t, x, y, yaw, _, _ in rows]
    assert twist_frame(parent).frame == "parent"
    still = [(t, 0.0, 0.0, 0.0, 0.0, 0.0) for t, *_ in rows]
    assert twist_frame(still).frame is None
    assert twist_frame(still).windows == 0
    # along a straight line heading +x both readings agree: no clear fit
    line = [(k / 10, 0.05 * k, 0.0, 0.0, 0.5, 0.0) for k in range(100)]
    assert twist_frame(line).frame is None


def test_wheel_offsets_from_wheel_and_caster_frames() -> None:
    four = {"wheel_fl": (0.25, 0.28), "wheel_fr": (0.25, -0.28), "wheel_rl": (-0.25, 0.28),
            "wheel_rr": (-0.25, -0.28)}
    assert wheel_offsets_from_tf(four) == [(0.25, 0.28), (0.25, -0.28), (-0.25, 0.28),
                                           (-0.25, -0.28)]
    # a differential drive: the wheels and the casters farthest from them along x
    diff = {"wheel_left": (0.0, 0.12), "wheel_right": (0.0, -0.12), "caster_fl": (0.08, 0.07),
            "caster_fr": (0.08, -0.07), "caster_bl": (-0.11, 0.09), "caster_br": (-0.11, -0.09)}
    assert wheel_offsets_from_tf(diff) == [(0.0, 0.12), (0.0, -0.12), (-0.11, 0.09),
                                           (-0.11, -0.09)]
    ahead = {"wheel_l": (-0.2, 0.2), "wheel_r": (-0.2, -0.2), "caster_l": (0.1, 0.1),
             "caster_r": (0.1, -0.1)}
    assert wheel_offsets_from_tf(ahead) == [(0.1, 0.1), (0.1, -0.1), (-0.2, 0.2), (-0.2, -0.2)]
    assert wheel_offsets_from_tf({"wheel_left": (0.0, 0.12), "wheel_right": (0.0, -0.12)}) is None
    assert wheel_offsets_from_tf({}) is None


@pytest.mark.parametrize("value", ["/odom", "base_link", "a: b", "#x", "yes", "null", "1.5", "",
                                   " sp", "-dash", 'q"uote'])
def test_scalar_reads_back(value: str) -> None:
    assert yaml.safe_load(f"k: {_scalar(value)}")["k"] == value


def test_cli_on_a_simulated_bag_then_extract_with_no_set(sim_bags: SimBags,
                                                         tmp_path: Path) -> None:
    bag = sim_bags.get("park", 8, seed=1)  # the one tests/extract uses
    out = tmp_path / "pipelines" / "simrobot.yaml"
    r = runner.invoke(data_app, ["init-pipeline", str(bag), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"{out}: pipeline 'simrobot'" in r.stdout
    assert "not decided: topics.image" in r.stderr
    cfg, sim = load_pipeline(out), load_pipeline("sim")
    assert cfg.frames == sim.frames
    assert cfg.odometry == sim.odometry
    # the camera is written commented out (geometry only); every other topic is the sim's
    assert cfg.topics == sim.topics.model_copy(update={"image": None, "camera_info": None})
    assert f"  # image: {sim.topics.image}\n" in out.read_text()
    r = runner.invoke(data_app, ["init-pipeline", str(bag), "--out", str(out)])
    assert r.exit_code == 1
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"error: {out}: already exists")
    r = runner.invoke(data_app, ["extract", str(bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "ex"), "-q"])
    assert r.exit_code == 0, r.output
    assert "ran traction, gridmaps, contacts" in r.stdout


# ---------------------------------------------------------------- the real bags beside the clone

REAL = SHARED / "realdata"
NEATO = ["drive_square", "finite-state-controller", "obstacle-avoider", "person_follower",
         "test-bag"]
needs_real = pytest.mark.skipif(not (REAL / "neato").is_dir(),
                                reason=f"real bags not found at {REAL}")


def _init(bag: Path, out: Path) -> Any:
    r = runner.invoke(data_app, ["init-pipeline", str(bag), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    return r


@needs_real
@pytest.mark.parametrize("name", NEATO)
def test_real_neato_bags(name: str, tmp_path: Path) -> None:
    out = tmp_path / f"{name}.yaml"
    r = _init(REAL / "neato" / name, out)
    cfg = load_pipeline(out)
    assert (cfg.topics.odom, cfg.topics.cmd, cfg.topics.cloud) == \
        ("/odom", "/cmd_vel", "/projected_stable_scan")
    assert (cfg.topics.image, cfg.topics.tf_static) == (None, "/tf_static")
    assert (cfg.frames.odom, cfg.frames.base) == ("odom", "base_footprint")
    assert cfg.odometry.twist_frame == "body"
    assert cfg.contacts.layers == ["geo_trav"]
    assert 0.2 <= cfg.robot.v_limits[1] <= 0.5  # the Neato's commands reach 0.3 m/s
    text = out.read_text()
    assert "#   odom -> base_footprint  (dynamic, /tf)" in text
    assert "#       base_link -> base_laser_link  (static, /tf_static)" in text
    assert "wheel_left_link at (0.000, 0.124)" in text
    # the drive wheels and the rear casters of the tf tree; the odometry's 5 Hz as the clock
    assert cfg.robot.wheel_offsets == [(0.0, 0.124), (0.0, -0.124), (-0.11, 0.09), (-0.11, -0.09)]
    assert cfg.traction.rate_hz == 5.0
    assert "not decided: robot.height" in r.stderr
    assert "robot.wheel_offsets" not in r.stderr
    # a planar laser never sees the floor: the disc the robot stands on is its evidence
    assert cfg.elevation.footprint_radius == 0.15


@needs_real
def test_real_neato_pipeline_drives_extract_with_no_set(tmp_path: Path) -> None:
    bag = REAL / "neato" / "drive_square"
    out = tmp_path / "neato.yaml"
    _init(bag, out)
    r = runner.invoke(data_app, ["extract", str(bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "traction"), "--stages", "traction", "-q"])
    assert r.exit_code == 0, r.output
    assert "ran traction" in r.stdout
    r = runner.invoke(data_app, ["extract", str(bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "all"), "-q"])
    assert r.exit_code == 0, r.output
    assert "ran traction, gridmaps, contacts" in r.stdout
    assert pq.read_metadata(tmp_path / "all" / "samples.parquet").num_rows > 0


@needs_real
def test_real_husky_stereo_wheel_odometry_is_the_command(tmp_path: Path) -> None:
    bag = REAL / "husky_stereo_2013.bag"
    out = tmp_path / "husky.yaml"
    _init(bag, out)
    cfg = load_pipeline(out)
    assert (cfg.topics.odom, cfg.topics.cmd) == ("/stereo_odometer/odometry", "/wheel_odometry")
    assert (cfg.frames.odom, cfg.frames.base) == ("utm", "mustang_base")
    assert cfg.odometry.twist_frame == "body"
    # the wheel odometry's twist is in its parent frame: written under its key
    assert cfg.odometry.cmd_twist_frame == "parent"
    r = runner.invoke(data_app, ["extract", str(bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "ex"), "-q"])
    assert r.exit_code == 0, r.output
    assert "ran traction" in r.stdout


@needs_real
@pytest.mark.parametrize(("bag", "odom", "axis", "gps"), [
    ("jackal_2015.bag", "/jackal_velocity_controller/odom", "z", None),
    ("husky_outdoor_2015.bag", "/husky_velocity_controller/odom", "y", "/fix")])
def test_real_bags_without_commands_take_the_imu(bag: str, odom: str, axis: str,
                                                 gps: str | None, tmp_path: Path) -> None:
    """No command: the wheel odometry is the command, the IMU's yaw rate (on the axis that
    follows the wheels' turns: the Husky's IMU is mounted rotated) and the GPS measure."""
    out = tmp_path / "p.yaml"
    r = _init(REAL / bag, out)
    assert "topics.cmd" not in r.stderr
    cfg = load_pipeline(out)
    assert cfg.topics.odom == cfg.topics.cmd == odom
    assert (cfg.topics.imu, cfg.topics.gps) == ("/imu/data", gps)
    assert (cfg.traction.measured_motion, cfg.traction.imu_yaw_axis) == ("imu", axis)
    r = runner.invoke(data_app, ["extract", str(REAL / bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "ex"), "-q"])
    assert r.exit_code == 0, r.output
    assert "ran traction" in r.stdout
    assert (tmp_path / "ex" / "states.parquet").exists()
