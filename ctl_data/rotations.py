"""Rotation arithmetic on arrays of quaternions and rigid transforms, for the tf buffer
(:mod:`ctl_data.tf`) and the pose track (:mod:`ctl_data.frames`): row-wise slerp, quaternions
to rotation matrices, and the closed-form inverse of rigid 4x4 transforms. Quaternions are
``(x, y, z, w)``, as ROS writes them."""

from __future__ import annotations

import numpy as np

__all__ = ["quaternion_matrices", "rigid_inverse", "slerp"]


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Row-wise slerp between unit quaternions (N, 4) ``(x, y, z, w)`` at fractions s (N,)."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / sin_t)
    w1 = np.where(small, s, np.sin(s * theta) / sin_t)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) ``(x, y, z, w)`` quaternions (any non-zero norm) -> (N, 3, 3) rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    s = 2.0 / (x * x + y * y + z * z + w * w)
    r = np.empty((len(q), 3, 3))
    r[:, 0, 0] = 1 - s * (y * y + z * z)
    r[:, 0, 1] = s * (x * y - z * w)
    r[:, 0, 2] = s * (x * z + y * w)
    r[:, 1, 0] = s * (x * y + z * w)
    r[:, 1, 1] = 1 - s * (x * x + z * z)
    r[:, 1, 2] = s * (y * z - x * w)
    r[:, 2, 0] = s * (x * z - y * w)
    r[:, 2, 1] = s * (y * z + x * w)
    r[:, 2, 2] = 1 - s * (x * x + y * y)
    return r


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): ``[R^T, -R^T t]``."""
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
