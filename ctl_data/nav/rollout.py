"""Mean propagation of paper Eq. 1 over a batch of rolled-out states, in torch.

    p_x' = p_x + dt * xi_x * v_cmd * cos(theta)
    p_y' = p_y + dt * xi_x * v_cmd * sin(theta)
    theta' = theta + dt * xi_z * w_cmd

with ``xi`` the predicted mean traction mu_t of each rollout (paper IV.F: "the robot dynamics are
propagated using the mean estimates"). The wheel contact points of a state are the contacts
stage's (:func:`ctl_data.contacts.wheel_positions`), batched.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def eq1_step(x: Tensor, y: Tensor, yaw: Tensor, v_cmd: Tensor, w_cmd: Tensor, xi_x: Tensor,
             xi_z: Tensor, dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """One step of Eq. 1 for every rollout (all arguments broadcast); yaw is not wrapped."""
    v = xi_x * v_cmd
    return (x + dt * v * torch.cos(yaw), y + dt * v * torch.sin(yaw), yaw + dt * xi_z * w_cmd)


def wheel_points(x: Tensor, y: Tensor, yaw: Tensor, offsets: Sequence[Sequence[float]]
                 ) -> tuple[Tensor, Tensor]:
    """Wheel contact points (..., 4) x and y of base poses (...) for base-frame ``offsets``
    (FL, FR, RL, RR; x forward, y left): :func:`ctl_data.contacts.wheel_positions` in torch."""
    off = torch.as_tensor(offsets, dtype=x.dtype)
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    wx = x[..., None] + c * off[:, 0] - s * off[:, 1]
    wy = y[..., None] + s * off[:, 0] + c * off[:, 1]
    return wx, wy
