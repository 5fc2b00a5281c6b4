"""Mean propagation of paper Eq. 1 over a batch of rolled-out states, in torch.

    p_x' = p_x + dt * xi_x * v_cmd * cos(theta)
    p_y' = p_y + dt * xi_x * v_cmd * sin(theta)
    theta' = theta + dt * xi_z * w_cmd

with ``xi`` the predicted mean traction mu_t of each rollout (paper IV.F: "the robot dynamics are
propagated using the mean estimates"). The wheel contact points of a state are the contacts
stage's (:func:`ctl_data.contacts.wheel_positions`), batched. Both take cos and sin of the yaw
(computed once per rollout step and shared), and both rollouts of :mod:`ctl_data.nav.mppi` (the
generic one and a model's fused one) call these same functions, so they agree to the bit on
where a rollout goes and which cells it reads.
"""

from __future__ import annotations

import torch
from torch import Tensor


def eq1_step(x: Tensor, y: Tensor, yaw: Tensor, c: Tensor, s: Tensor, v: Tensor, w: Tensor,
             dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """One step of Eq. 1 for every rollout: ``c, s`` = cos, sin of ``yaw``; ``v = xi_x v_cmd``,
    ``w = xi_z w_cmd`` (the velocities the traction leaves of the command). Yaw is not wrapped."""
    return (torch.addcmul(x, v, c, value=dt), torch.addcmul(y, v, s, value=dt),
            torch.add(yaw, w, alpha=dt))


def wheel_points(x: Tensor, y: Tensor, c: Tensor, s: Tensor, offsets: Tensor
                 ) -> tuple[Tensor, Tensor]:
    """Wheel contact points (K, W) x and y of base poses (K,) with ``c, s`` = cos, sin of their
    yaw, for base-frame ``offsets`` (W, 2) (FL, FR, RL, RR; x forward, y left)."""
    cw, sw = c[:, None], s[:, None]
    ox, oy = offsets[:, 0], offsets[:, 1]
    wx = torch.addcmul(x[:, None], cw, ox).sub_(sw * oy)
    wy = torch.addcmul(y[:, None], sw, ox).addcmul_(cw, oy)
    return wx, wy
