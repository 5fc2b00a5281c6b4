"""The sampling MPC of paper IV.F (MPPI), vectorised over rollouts (and, in the model, members).

Each control step, from the odometry state x_0 = (x, y, yaw) with velocity (vx, wz):

1. K control sequences ``V_k = clip(U + eps_k)``, eps_k ~ N(0, diag(noise_v^2, noise_w^2)) per
   step, clipped to the robot's limits; rollout 0 is the nominal ``U`` itself (eps_0 = 0).
2. Each is rolled out T steps by :func:`ctl_data.nav.rollout.eq1_step` with the model's mean
   traction mu_t at the wheel contacts of x_t (mean propagation), and costs the sum over
   t = 0..T-1 of the stage cost

       C_t = w1 |p_t - goal| + w2 max(0, r_t - 1) + w3 (|1 - mu_x| + |1 - mu_z|) + c_u f_t

   plus ``w1 |p_T - goal|`` at the end (mu_T is not needed for the last state). r_t is the
   model's variance ratio (:meth:`~ctl_data.nav.models.TractionModel.risk`: by default the
   largest predicted variance over the model's tau, ``nav.cost.variance``; unseen cells priced
   as the most uncertain seen cell of the map), f_t the fraction of the wheel cells the map has
   not seen,
   c_u = ``cost.unseen`` (docs/navigation.md says why these units).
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
from ctl_data.nav.models import Rollouts, TractionModel
from ctl_data.nav.rollout import eq1_step, wheel_points


@dataclass
class MppiStep:
    """What one control step decided, and what it predicted where the robot is (the plan itself,
    the warm start of the next step, is :attr:`Mppi.plan_u`)."""

    u: tuple[float, float]
    fallback: bool  # the step failed and the buffered plan's next control was applied
    s2_now: float  # predicted variance at x_0 (weighted over rollouts), z-units, xi_x + xi_z
    risk_now: float  # relative variance r at x_0 (weighted over rollouts)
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
        self.offsets = torch.tensor([list(map(float, o)) for o in wheel_offsets],
                                    dtype=torch.float32)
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
    def rollout(self, state: Sequence[float], controls: Tensor) -> Rollouts:
        """Roll the K control sequences (K, T, 2) out from ``state`` = (x, y, yaw, vx, wz):
        the model's fused rollout where it has one, else :meth:`rollout_generic`."""
        fused = getattr(self.model, "rollout", None)
        if fused is not None:
            out: Rollouts = fused(state, controls, self.offsets, self.cfg.dt)
            return out
        return self.rollout_generic(state, controls)

    @torch.no_grad()
    def rollout_generic(self, state: Sequence[float], controls: Tensor) -> Rollouts:
        """Eq. 1 step by step with the model's :meth:`predict` at the wheels of each state."""
        k, t_max = controls.shape[:2]
        x, y, yaw = (torch.full((k,), float(v)) for v in state[:3])
        vel = torch.tensor([float(state[3]), float(state[4])]).expand(k, 2)
        pos = torch.empty(t_max + 1, k, 2)
        mu, s2 = torch.empty(t_max, k, 2), torch.empty(t_max, k, 2)
        s2_epi = torch.empty(t_max, k, 2)
        unseen = torch.empty(t_max, k)
        pos[0, :, 0], pos[0, :, 1] = x, y
        for t in range(t_max):
            u = controls[:, t]
            c, s = torch.cos(yaw), torch.sin(yaw)
            wx, wy = wheel_points(x, y, c, s, self.offsets)
            pred = self.model.predict(wx, wy, vel, u)
            mu[t], s2[t], unseen[t], s2_epi[t] = pred.mu, pred.s2, pred.unseen, pred.s2_epi
            v = pred.mu * u
            x, y, yaw = eq1_step(x, y, yaw, c, s, v[:, 0], v[:, 1], self.cfg.dt)
            pos[t + 1, :, 0], pos[t + 1, :, 1] = x, y
            vel = v
        return Rollouts(pos, mu, s2, unseen, s2_epi)

    def costs(self, ro: Rollouts, goal: Sequence[float]) -> tuple[Tensor, Tensor]:
        """Total cost per rollout (K,) (module docstring), and the relative variance (T, K)."""
        c = self.cost
        d = torch.hypot(ro.pos[..., 0] - float(goal[0]), ro.pos[..., 1] - float(goal[1]))
        r = self.model.risk(ro.s2, ro.unseen, ro.s2_epi)
        total = c.w_goal * (d[:-1].sum(0) + d[-1])
        total += c.w_variance * (r - 1.0).clamp(min=0.0).sum(0)
        total += c.w_slip * (1.0 - ro.mu).abs().sum((0, 2))
        if c.unseen:
            total += c.unseen * ro.unseen.sum(0)
        return total, r

    def step(self, state: Sequence[float], goal: Sequence[float]) -> MppiStep:
        """One control step from ``state`` = (x, y, yaw, vx, wz) towards ``goal`` = (x, y)."""
        controls = self.sample()
        ro = self.rollout(state, controls)
        costs, risk = self.costs(ro, goal)
        if not bool(torch.isfinite(costs).all()):
            self.fallbacks += 1
            u0 = self.plan_u[0].clone()
            self.plan_u = torch.cat([self.plan_u[1:], self.plan_u[-1:]])
            return MppiStep((float(u0[0]), float(u0[1])), True, float("nan"), float("nan"),
                        (float("nan"), float("nan")), float("nan"))
        w = torch.softmax(-(costs - costs.min()) / self.cfg.temperature, 0)
        new = (w[:, None, None] * controls).sum(0)
        self.plan_u = torch.cat([new[1:], new[-1:]])
        mu_now = (w[:, None] * ro.mu[0]).sum(0)
        return MppiStep((float(new[0, 0]), float(new[0, 1])), False,
                    float((w * ro.s2[0].sum(1)).sum()), float((w * risk[0]).sum()),
                    (float(mu_now[0]), float(mu_now[1])), float(costs.min()))
