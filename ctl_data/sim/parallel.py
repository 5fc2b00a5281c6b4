"""A recording's camera frames, rendered in this process or in worker processes.

Each frame is rendered at the true pose of its physics step with its own seeded depth noise
(:func:`render_frame`), so the frames do not depend on where, or in how many processes, they
are rendered. :func:`encoded_frames` renders them here for a short drive or one worker, else in
``workers`` processes (:func:`render_frames`).

Workers are fresh interpreters (``python -m ctl_data.sim.render_worker``) talking pickles over
their stdin/stdout: no ``fork`` (a forked child of a process whose OpenCV thread pool has run can
deadlock) and no ``multiprocessing`` spawn (which re-imports the caller's main script). Each worker
gets the world, the trajectory and its share of frame indices (round robin) once, then streams
back encoded frames; the parent reads them in frame order, so the output does not depend on the
number of workers. A worker dies with its parent (:func:`ctl_data.workers.die_with_parent`).

The pickles travel only over the pipes between this process and the children it started (as
multiprocessing itself does); nothing is ever unpickled from a file.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ctl_data.sim.camera import Frame, Renderer, encode_jpeg, pose_matrix
from ctl_data.workers import worker_env

if TYPE_CHECKING:
    from ctl_data.sim.options import SimOptions
    from ctl_data.sim.robot import Trajectory
    from ctl_data.sim.world import World

#: the module each worker process runs (``python -m``)
WORKER_MODULE = "ctl_data.sim.render_worker"


@dataclass(frozen=True)
class EncodedFrame:
    """A rendered frame ready for its messages."""

    jpeg: bytes
    points: np.ndarray  # (N, 3) float32, optical frame
    colors: np.ndarray  # (N, 3) uint8


def render_frame(renderer: Renderer, traj: Trajectory, opts: SimOptions, seed: int,
                 env_id: int, k: int) -> Frame:
    """Frame of physics step ``k`` (the true pose then; its own seeded depth noise)."""
    m = pose_matrix(traj.x[k], traj.y[k], traj.z[k], traj.roll[k], traj.pitch[k], traj.yaw[k])
    rng = np.random.default_rng([int(seed), env_id, 4, int(k)])
    return renderer.render(m @ opts.camera.base_T_camera, rng)


def render_encoded(renderer: Renderer, traj: Trajectory, opts: SimOptions, seed: int,
                   env_id: int, k: int) -> EncodedFrame:
    fr = render_frame(renderer, traj, opts, seed, env_id, k)
    return EncodedFrame(encode_jpeg(fr.rgb, opts.camera.jpeg_quality), fr.points, fr.colors)


def encoded_frames(world: World, traj: Trajectory, opts: SimOptions, seed: int,
                   env_id: int) -> Iterator[EncodedFrame]:
    """Rendered frames in time order (in worker processes when workers > 1)."""
    idx = list(range(0, len(traj.t), opts.camera_every))
    workers = opts.workers or min(2, os.cpu_count() or 1)
    if workers <= 1 or len(idx) < 40:
        renderer = Renderer(world, opts.camera)
        for k in idx:
            yield render_encoded(renderer, traj, opts, seed, env_id, k)
        return
    yield from render_frames(world, traj, opts, seed, env_id, idx, workers)


def render_frames(world: World, traj: Trajectory, opts: SimOptions, seed: int, env_id: int,
                  idx: list[int], workers: int) -> Iterator[EncodedFrame]:
    """Encoded frames for ``idx`` in order, rendered by ``workers`` processes."""
    env = worker_env({**os.environ, "OPENCV_FOR_THREADS_NUM": "1", "OMP_NUM_THREADS": "1"})
    procs = [
        subprocess.Popen([sys.executable, "-m", WORKER_MODULE], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, env=env)
        for _ in range(workers)
    ]
    try:
        for w, p in enumerate(procs):
            assert p.stdin is not None
            pickle.dump((world, traj, opts, seed, env_id, idx[w::workers]), p.stdin,
                        protocol=pickle.HIGHEST_PROTOCOL)
            p.stdin.close()
        for j in range(len(idx)):
            out = procs[j % workers].stdout
            assert out is not None
            try:
                yield pickle.load(out)
            except EOFError:
                raise RuntimeError(f"render worker {j % workers} exited early "
                                   f"(frame {idx[j]})") from None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
            if p.stdout is not None:
                p.stdout.close()
