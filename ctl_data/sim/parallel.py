"""Render camera frames in worker processes.

Workers are started with ``spawn`` (a forked child of a process whose OpenCV thread pool is
running can deadlock) and get the world and trajectory once, in their initializer. Each frame's
noise comes from its own seeded generator, so the output does not depend on the number of
workers; results come back in frame order.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ctl_data.sim.camera import Frame
    from ctl_data.sim.recording import SimOptions
    from ctl_data.sim.robot import Trajectory
    from ctl_data.sim.world import World

_STATE: dict[str, Any] = {}


def _init(world: World, traj: Trajectory, opts: SimOptions, seed: int, env_id: int) -> None:
    import cv2

    from ctl_data.sim.camera import Renderer

    cv2.setNumThreads(1)
    _STATE.update(renderer=Renderer(world, opts.camera), traj=traj, opts=opts, seed=seed,
                  env_id=env_id)


def _work(k: int) -> Frame:
    from ctl_data.sim.recording import _render_one

    s = _STATE
    return _render_one(s["renderer"], s["traj"], s["opts"], s["seed"], s["env_id"], k)


def render_frames(world: World, traj: Trajectory, opts: SimOptions, seed: int, env_id: int,
                  idx: list[int], workers: int) -> Iterator[Frame]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init,
                  initargs=(world, traj, opts, seed, env_id)) as pool:
        yield from pool.imap(_work, idx, chunksize=2)
