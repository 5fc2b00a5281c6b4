"""The sampling MPC of paper IV.F (MPPI), vectorised over rollouts (and, in the model, members).

Each control step, from the odometry state x_0 = (x, y, yaw) with velocity (vx, wz):

1. K control sequences ``V_k = clip(U + eps_k)``, eps_k ~ N(0, diag(noise_v^2, noise_w^2)) per
   step, clipped to the robot's limits; rollout 0 is the nominal ``U`` itself (eps_0 = 0).
2. Each is rolled out T steps by :func:`ctl_data.nav.rollout.eq1_step` with the model's mean
   traction mu_t at the wheel contacts of x_t (mean propagation), accumulating the stage cost

       C_t = w1 |p_t - goal| + w2 (s2_x + s2_z) + w3 (|1 - mu_x| + |1 - mu_z|) + c_u f_t

   (f_t: fraction of the wheel cells the map has not seen, c_u = ``cost.unseen``) for
   t = 0..T-1, plus ``w1 |p_T - goal|`` at the end (mu_T is not needed for the last state).
3. Weights ``w_k = softmax(-(S_k - min S) / lambda)``; the new plan ``U = sum_k w_k V_k``.
4. The first control is applied; the rest, shifted by one step (last repeated), is kept: it
   warm-starts the next step and is the fallback when a step cannot be computed (non-finite
   costs), as the paper keeps u_{1:T-1} in a buffer.

The MPPI control-cost term (lambda u^T Sigma^-1 eps) is left out: the perturbations are clipped
to the limits, and the paper's cost has no control term.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ctl_data.nav.config import CostConfig, MppiConfig
from ctl_data.nav.models import TractionModel
from ctl_data.nav.rollout import eq1_step, wheel_points


@dataclass
class Plan:
    """What one control step decided, and what it predicted where the robot is."""

    u: tuple[float, float]
    fallback: bool  # the step failed and the buffered plan's next control was applied
    s2_now: float  # predicted variance at x_0 (weighted over rollouts), z-units, xi_x + xi_z
    mu_now: tuple[float, float]  # predicted mean traction at x_0 (weighted over rollouts)
    cost_min: float


class Mppi:
    """One controller per trial: it holds the warm-start plan and its own random stream."""

    def __init__(self, model: TractionModel, mppi: MppiConfig, cost: CostConfig,
                 v_limits: Sequence[float], w_limits: Sequence[float],
                 wheel_offsets: Sequence[Sequence[float]], seed: int) -> None:
        self.model, self.cfg, self.cost = model, mppi, cost
        self.lo = torch.tensor([v_limits[0], w_limits[0]], dtype=torch.float32)
        self.hi = torch.tensor([v_limits[1], w_limits[1]], dtype=torch.float32)
        self.std = torch.tensor([mppi.noise_v, mppi.noise_w], dtype=torch.float32)
        self.offsets = [list(map(float, o)) for o in wheel_offsets]
        self.gen = torch.Generator().manual_seed(int(seed))
        self.plan_u = torch.zeros(mppi.horizon, 2)
        self.fallbacks = 0

    def sample(self) -> Tensor:
        """(K, T, 2) clipped control sequences; row 0 is the nominal plan."""
        k, t = self.cfg.rollouts, self.cfg.horizon
        eps = torch.randn((k, t, 2), generator=self.gen) * self.std
        eps[0] = 0.0
        return torch.clamp(self.plan_u + eps, self.lo, self.hi)

    @torch.no_grad()
    def rollout(self, state: Sequence[float], goal: Sequence[float], controls: Tensor,
                keep_path: bool = False) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
        """Costs (K,), positions (K, T + 1, 2) if ``keep_path``, and mu, s2 at x_0 (K, 2)."""
        k, t_max = controls.shape[:2]
        dt, c = self.cfg.dt, self.cost
        x = torch.full((k,), float(state[0]))
        y = torch.full((k,), float(state[1]))
        yaw = torch.full((k,), float(state[2]))
        vel = torch.tensor([float(state[3]), float(state[4])]).expand(k, 2)
        gx, gy = float(goal[0]), float(goal[1])
        total = torch.zeros(k)
        path = torch.empty(k, t_max + 1, 2) if keep_path else None
        mu0 = s20 = torch.zeros(k, 2)
        for t in range(t_max):
            if path is not None:
                path[:, t, 0], path[:, t, 1] = x, y
            u = controls[:, t]
            wx, wy = wheel_points(x, y, yaw, self.offsets)
            pred = self.model.predict(wx, wy, vel, u)
            if t == 0:
                mu0, s20 = pred.mu, pred.s2
            total += (c.w_goal * torch.hypot(x - gx, y - gy)
                      + c.w_variance * pred.s2.sum(1)
                      + c.w_slip * (1.0 - pred.mu).abs().sum(1)
                      + c.unseen * pred.unseen)
            x, y, yaw = eq1_step(x, y, yaw, u[:, 0], u[:, 1], pred.mu[:, 0], pred.mu[:, 1], dt)
            vel = pred.mu * u
        if path is not None:
            path[:, t_max, 0], path[:, t_max, 1] = x, y
        total += c.w_goal * torch.hypot(x - gx, y - gy)
        return total, path, mu0, s20

    def step(self, state: Sequence[float], goal: Sequence[float]) -> Plan:
        """One control step from ``state`` = (x, y, yaw, vx, wz) towards ``goal`` = (x, y)."""
        controls = self.sample()
        costs, _, mu0, s20 = self.rollout(state, goal, controls)
        if not bool(torch.isfinite(costs).all()):
            self.fallbacks += 1
            u0 = self.plan_u[0].clone()
            self.plan_u = torch.cat([self.plan_u[1:], self.plan_u[-1:]])
            return Plan((float(u0[0]), float(u0[1])), True, float("nan"),
                        (float("nan"), float("nan")), float("nan"))
        w = torch.softmax(-(costs - costs.min()) / self.cfg.temperature, 0)
        new = (w[:, None, None] * controls).sum(0)
        self.plan_u = torch.cat([new[1:], new[-1:]])
        mu_now = (w[:, None] * mu0).sum(0)
        return Plan((float(new[0, 0]), float(new[0, 1])), False,
                    float((w * s20.sum(1)).sum()), (float(mu_now[0]), float(mu_now[1])),
                    float(costs.min()))
