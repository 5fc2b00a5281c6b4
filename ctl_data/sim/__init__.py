"""Simulated ground-robot bags: five environments after the paper (+ a mixed one).

``record(env, out, duration, seed)`` builds the world (:mod:`ctl_data.sim.environments`), drives
the robot through it (:mod:`ctl_data.sim.robot`), renders the RGB-D camera
(:mod:`ctl_data.sim.camera`) and writes a bare MCAP bag of ROS 2 Humble messages plus a
``<bag>.truth.npz`` sidecar (:mod:`ctl_data.sim.recording`), with the options of
:mod:`ctl_data.sim.options` and the frames of :mod:`ctl_data.sim.parallel`. See
``docs/simulator.md``.
"""

from ctl_data.sim.camera import CameraSpec, Renderer
from ctl_data.sim.environments import ENVIRONMENTS, build_world, check_env
from ctl_data.sim.options import SimOptions, Topics, options_from_pipeline, parse_duration
from ctl_data.sim.recording import CAMERA_FRAME, EPOCH_NS, record, record_all, truth_path
from ctl_data.sim.robot import RobotModel, simulate_motion
from ctl_data.sim.world import World

__all__ = [
    "CAMERA_FRAME",
    "ENVIRONMENTS",
    "EPOCH_NS",
    "CameraSpec",
    "Renderer",
    "RobotModel",
    "SimOptions",
    "Topics",
    "World",
    "build_world",
    "check_env",
    "options_from_pipeline",
    "parse_duration",
    "record",
    "record_all",
    "simulate_motion",
    "truth_path",
]
