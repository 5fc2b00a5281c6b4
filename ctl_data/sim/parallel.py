"""Render camera frames in worker processes.

Workers are fresh interpreters (``python -m ctl_data.sim.parallel``) talking pickles over their
stdin/stdout: no ``fork`` (a forked child of a process whose OpenCV thread pool has run can
deadlock) and no ``multiprocessing`` spawn (which re-imports the caller's main script). Each worker
gets the world, the trajectory and its share of frame indices (round robin) once, then streams
back encoded frames; the parent reads them in frame order, so the output does not depend on the
number of workers (each frame's noise has its own seeded generator).

The pickles travel only over the pipes between this process and the children it started (as
multiprocessing itself does); nothing is ever unpickled from a file.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, BinaryIO

if TYPE_CHECKING:
    from ctl_data.sim.recording import EncodedFrame, SimOptions
    from ctl_data.sim.robot import Trajectory
    from ctl_data.sim.world import World


def render_frames(world: World, traj: Trajectory, opts: SimOptions, seed: int, env_id: int,
                  idx: list[int], workers: int) -> Iterator[EncodedFrame]:
    """Encoded frames for ``idx`` in order, rendered by ``workers`` processes."""
    env = {**os.environ, "OPENCV_FOR_THREADS_NUM": "1", "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen([sys.executable, "-m", "ctl_data.sim.parallel"], stdin=subprocess.PIPE,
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


def _serve(inp: BinaryIO, out: BinaryIO) -> None:
    import cv2

    from ctl_data.sim.camera import Renderer
    from ctl_data.sim.recording import render_encoded

    cv2.setNumThreads(1)
    world, traj, opts, seed, env_id, ks = pickle.load(inp)
    renderer = Renderer(world, opts.camera)
    for k in ks:
        pickle.dump(render_encoded(renderer, traj, opts, seed, env_id, k), out,
                    protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()


def main(argv: Any = None) -> None:
    # the parent stopped reading (an error or Ctrl-C): end quietly
    with contextlib.suppress(BrokenPipeError, KeyboardInterrupt):
        _serve(sys.stdin.buffer, sys.stdout.buffer)


if __name__ == "__main__":
    main()
