"""One render worker process of :func:`ctl_data.sim.parallel.render_frames`.

Run as ``python -m ctl_data.sim.render_worker`` (never imported by the package, so that running
it as ``__main__`` does not meet an already imported copy of itself): it reads one pickle
``(world, trajectory, options, seed, env_id, frame indices)`` from stdin and writes one
:class:`~ctl_data.sim.parallel.EncodedFrame` pickle per index to stdout, in order.
"""

from __future__ import annotations

import contextlib
import pickle
import sys
from typing import Any, BinaryIO

import cv2

from ctl_data.sim.camera import Renderer
from ctl_data.sim.parallel import render_encoded
from ctl_data.workers import die_with_parent


def _serve(inp: BinaryIO, out: BinaryIO) -> None:
    cv2.setNumThreads(1)
    world, traj, opts, seed, env_id, ks = pickle.load(inp)
    renderer = Renderer(world, opts.camera)
    for k in ks:
        pickle.dump(render_encoded(renderer, traj, opts, seed, env_id, k), out,
                    protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()


def main(argv: Any = None) -> None:
    die_with_parent()  # the parent's pid comes in the environment (workers.worker_env)
    # the parent stopped reading (an error or Ctrl-C): end quietly
    with contextlib.suppress(BrokenPipeError, KeyboardInterrupt):
        _serve(sys.stdin.buffer, sys.stdout.buffer)


if __name__ == "__main__":
    main()
