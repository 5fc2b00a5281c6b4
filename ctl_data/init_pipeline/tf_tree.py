"""The robot in a surveyed bag's tf tree: which frames connect, where a frame sits in the base
frame, and the ground contacts (wheel and caster frames) as ``robot.wheel_offsets``.

Pure functions of a :class:`~ctl_data.init_pipeline.survey.Survey`'s edges (the first transform
of each); the decisions (:mod:`ctl_data.init_pipeline.decide`) call them.
"""

from __future__ import annotations

import math
import re

import numpy as np

from ctl_data.init_pipeline.survey import Survey

#: Frames of the robot's ground contacts in the tf tree, by name.
CONTACT_NAMES = re.compile(r"wheel|caster")

XY = tuple[float, float]


def connected(s: Survey, frame: str, anchors: set[str]) -> bool:
    """Whether ``frame`` reaches one of ``anchors`` along tf edges (either direction)."""
    neighbours: dict[str, set[str]] = {}
    for e in s.edges.values():
        neighbours.setdefault(e.parent, set()).add(e.child)
        neighbours.setdefault(e.child, set()).add(e.parent)
    todo, seen = [frame], {frame}
    while todo:
        f = todo.pop()
        if f in anchors:
            return True
        for n in neighbours.get(f, set()) - seen:
            seen.add(n)
            todo.append(n)
    return False


def pose_in(s: Survey, frame: str, base: str) -> np.ndarray | None:
    """``base_T_frame`` from the first transform of each edge, or None if not connected."""
    def up(f: str) -> dict[str, np.ndarray]:  # ancestor -> ancestor_T_f
        out, acc, seen = {f: np.eye(4)}, np.eye(4), {f}
        while f in s.edges and s.edges[f].parent not in seen:
            acc = s.edges[f].transform @ acc
            f = s.edges[f].parent
            seen.add(f)
            out[f] = acc
        return out

    a_frame, a_base = up(frame), up(base)
    common = [f for f in a_frame if f in a_base]
    if not common:
        return None
    pose: np.ndarray = np.linalg.inv(a_base[common[0]]) @ a_frame[common[0]]
    return pose


def contacts_in(s: Survey, base: str) -> tuple[dict[str, XY], str]:
    """Positions (x, y) in ``base`` of the tf frames named as wheels or casters."""
    frames = sorted(f for f in {*s.edges, *(e.parent for e in s.edges.values())}
                    if CONTACT_NAMES.search(f.lower()))
    out: dict[str, XY] = {}
    for f in frames:
        m = pose_in(s, f, base)
        if m is not None and math.hypot(m[0, 3], m[1, 3]) < 5.0:
            out[f] = (round(float(m[0, 3]), 3), round(float(m[1, 3]), 3))
    return out, ", ".join(f"{f} at ({x:.3f}, {y:.3f})" for f, (x, y) in out.items())


def wheel_offsets_from_tf(points: dict[str, XY]) -> list[XY] | None:
    """FL, FR, RL, RR from the wheel and caster frames: four or more wheels, the front-most and
    rear-most of each side; two wheels (a differential drive), the wheels and, on each side,
    the caster farthest along x from them. None when they do not make four contacts."""
    wheels = {f: p for f, p in points.items() if "wheel" in f.lower()}
    casters = {f: p for f, p in points.items() if "caster" in f.lower()}

    def sides(pts: dict[str, XY]) -> tuple[list[XY], ...]:
        left = sorted((p for p in pts.values() if p[1] > 0.01), reverse=True)
        right = sorted((p for p in pts.values() if p[1] < -0.01), reverse=True)
        return left, right

    wl, wr = sides(wheels)
    if len(wl) >= 2 and len(wr) >= 2 and wl[0][0] > wl[-1][0] and wr[0][0] > wr[-1][0]:
        return [wl[0], wr[0], wl[-1], wr[-1]]
    cl, cr = sides(casters)
    if len(wl) == 1 and len(wr) == 1 and cl and cr:
        far_l = max(cl, key=lambda p: abs(p[0] - wl[0][0]))
        far_r = max(cr, key=lambda p: abs(p[0] - wr[0][0]))
        if far_l[0] < wl[0][0] and far_r[0] < wr[0][0]:  # casters behind: the wheels are front
            return [wl[0], wr[0], far_l, far_r]
        if far_l[0] > wl[0][0] and far_r[0] > wr[0][0]:
            return [far_l, far_r, wl[0], wr[0]]
    return None

