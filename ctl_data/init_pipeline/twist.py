"""The frame of an Odometry's twist (body or parent, ``odometry.twist_frame``), told from the
odometry's own poses: pure, on the poses a survey read
(:attr:`~ctl_data.init_pipeline.survey.TopicFacts.poses`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TwistFrame:
    """Which frame an Odometry's twist is in, told from its own poses."""

    frame: str | None  # "body", "parent", or None: could not tell
    windows: int  # moving windows compared
    err_body: float  # median |pose velocity - twist read as body|, m/s
    err_parent: float  # ... read as parent

    def text(self, topic: str) -> str:
        if not self.windows:
            return f"{topic} did not move enough to tell the frame of its twist"
        return (f"the twist of {topic} matches its poses' velocity "
                f"{'as ' + self.frame if self.frame else 'in neither frame clearly'}: median "
                f"error {self.err_body:.3f} m/s read as body, {self.err_parent:.3f} m/s as "
                f"parent, over {self.windows} moving {TWIST_WINDOW_S:g} s windows")


#: Length of the windows over which an odometry's pose velocity is compared with its twist, s.
TWIST_WINDOW_S = 0.5
#: The fewest moving windows to tell a twist's frame, how much better the chosen frame must fit
#: (median error at most this fraction of the other's), and by how much at least, m/s.
TWIST_MIN_WINDOWS, TWIST_RATIO, TWIST_MIN_GAP = 10, 0.5, 0.05


def twist_frame(poses: list[tuple[float, ...]]) -> TwistFrame:
    """Body or parent frame of an Odometry's twist (``odometry.twist_frame``), from its poses.

    Over windows of about :data:`TWIST_WINDOW_S`, the velocity of the pose (difference of the
    positions) is compared with the window's mean twist read as a body-frame velocity (rotated
    by the yaw) and as a parent-frame one; the frame whose median error is at most
    :data:`TWIST_RATIO` of the other's, and :data:`TWIST_MIN_GAP` below it, is the answer, when
    at least :data:`TWIST_MIN_WINDOWS` windows moved faster than 5 cm/s."""
    p = np.asarray(poses, dtype=float).reshape(-1, 6)
    if len(p) < 3:
        return TwistFrame(None, 0, math.nan, math.nan)
    t = p[:, 0]
    step = float(np.median(np.diff(t)))
    k = max(1, round(TWIST_WINDOW_S / step)) if step > 0 else 1
    if len(p) <= k:
        return TwistFrame(None, 0, math.nan, math.nan)
    dt = t[k:] - t[:-k]
    ok = dt > 0
    vel = np.stack([p[k:, 1] - p[:-k, 1], p[k:, 2] - p[:-k, 2]], 1) / np.where(ok, dt, 1)[:, None]
    yaw = p[:-k, 3] + np.angle(np.exp(1j * (p[k:, 3] - p[:-k, 3]))) / 2
    c = np.cumsum(np.vstack([np.zeros(2), p[:, 4:6]]), 0)
    twist = (c[k + 1:] - c[:-k - 1]) / (k + 1)  # mean of samples i..i+k
    cos, sin = np.cos(yaw), np.sin(yaw)
    as_body = np.stack([cos * twist[:, 0] - sin * twist[:, 1],
                        sin * twist[:, 0] + cos * twist[:, 1]], 1)
    moving = ok & (np.hypot(vel[:, 0], vel[:, 1]) > 0.05) & np.isfinite(vel).all(1) \
        & np.isfinite(twist).all(1)
    n = int(moving.sum())
    if n < TWIST_MIN_WINDOWS:
        return TwistFrame(None, n if n else 0, math.nan, math.nan)
    e_body = float(np.median(np.linalg.norm(vel - as_body, axis=1)[moving]))
    e_parent = float(np.median(np.linalg.norm(vel - twist, axis=1)[moving]))
    gap = abs(e_body - e_parent) >= TWIST_MIN_GAP  # a straight drive along x fits both
    frame = None if not gap else "body" if e_body <= TWIST_RATIO * e_parent else \
        "parent" if e_parent <= TWIST_RATIO * e_body else None
    return TwistFrame(frame, n, e_body, e_parent)

