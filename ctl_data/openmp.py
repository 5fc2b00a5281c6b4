"""How torch's OpenMP threads wait between parallel regions, for the ``extract`` command.

torch's CPU wheels run their parallel regions on GNU OpenMP (libgomp). When a region ends, its
worker threads busy-wait for the next one for up to ``GOMP_SPINCOUNT`` iterations (300,000
where neither it nor ``OMP_WAIT_POLICY`` is set) before they sleep. In the extraction the
backbone's two threads share the two cores with the pass over the bag (``visual.overlap``) and
with whatever else runs: a spinning worker holds a core that the pass or the backbone's own
thread needs, and the spin counts as CPU time. ``OMP_WAIT_POLICY=PASSIVE`` makes the workers
sleep at once; a region then wakes them (a futex call, microseconds, against the milliseconds
of a matrix product of the backbone). It changes no value: how threads wait is not how the
work is split (that is the thread count, unchanged).

libgomp reads the variables once, when it is loaded (``import torch``), so
:func:`prefer_passive_wait` sets the policy only before that, and only where the user has set
neither variable (theirs wins). bench/README.md (extraction start-up) has the measurement.
"""

from __future__ import annotations

import os
import sys

POLICY = "OMP_WAIT_POLICY"
SPINCOUNT = "GOMP_SPINCOUNT"


def prefer_passive_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for this process (and its children) where neither it nor
    ``GOMP_SPINCOUNT`` is set and torch is not imported yet; True where it was set here."""
    if "torch" in sys.modules or POLICY in os.environ or SPINCOUNT in os.environ:
        return False
    os.environ[POLICY] = "PASSIVE"
    return True
