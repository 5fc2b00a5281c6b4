"""What the controller asks of traction: mu_t and s2_t at the four wheel contacts of a state.

- :class:`EnsembleTraction`: a trained T^i (a stage checkpoint). Its terrain features are looked
  up in the robot's own local map (:class:`LocalMap`, built online by the gridmap mapper, the
  code of ``extract``), its state inputs named by the checkpoint's ``v_columns``.
- :class:`OracleTraction`: the simulator's noise-free traction law under the wheels (upper
  reference: it knows the terrain, reads no map).
- :class:`ConstantTraction`: mu = 1, s2 = 0 everywhere (lower reference: Eq. 1 without slip).

State inputs of a rolled-out state (``v_columns``): ``v_cmd``, ``w_cmd`` are the rollout's own
control at that step; ``vx``, ``wz`` its propagated mean velocity: the odometry twist at t = 0,
then ``mu_{t-1} * u_{t-1}`` (the velocity with which Eq. 1 moved it into x_t). Any other column
is refused. A model with both ``vx`` and ``v_cmd`` (or ``wz`` and ``w_cmd``) is refused unless
``nav.allow_velocity_ratio``: in a rollout vx / v_cmd is the previous step's mu, so such a model
reads the traction it already has, not the terrain ahead (docs/navigation.md, "State inputs").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from ctl_data.errors import CheckpointError
from ctl_data.nav.rollout import eq1_step, wheel_points
from ctl_data.sim.terrain import XI_CLIP, traction_law
from ctl_data.sim.world import World
from ctl_data.traction_map.predictor import LocalMap, MapPredictor, MemberStack
from ctl_data.train.checkpoints import StageCheckpoint

__all__ = ["ROLLOUT_INPUTS", "ConstantTraction", "EnsembleTraction", "LocalMap", "MemberStack",
           "OracleTraction", "Prediction", "Rollouts", "TractionModel", "check_inputs"]

#: State-input columns a rollout can give, and where each comes from.
ROLLOUT_INPUTS = {"vx": "velocity", "wz": "velocity", "v_cmd": "command", "w_cmd": "command"}


@dataclass
class Prediction:
    """Per rollout (K,): mean traction (K, 2) in label units, total variance (aleatoric +
    epistemic, K x 2) and its epistemic part (K x 2) in the model's z-scored target units, and
    the fraction of the four wheel cells the map has not seen."""

    mu: Tensor
    s2: Tensor
    unseen: Tensor
    s2_epi: Tensor


@dataclass
class Rollouts:
    """K rollouts of T steps: positions (T + 1, K, 2) from x_0, and per step t < T the mean
    traction mu_t (T, K, 2, label units), total variance s2_t and its epistemic part
    (T, K, 2, z-units) and unseen fraction f_t (T, K) at the wheels of x_t."""

    pos: Tensor
    mu: Tensor
    s2: Tensor
    unseen: Tensor
    s2_epi: Tensor


class TractionModel(Protocol):
    """What :class:`ctl_data.nav.mppi.Mppi` rolls out with. A model may also have a fused
    ``rollout(state, controls, offsets, dt) -> Rollouts`` (:class:`EnsembleTraction`), which
    must equal the generic rollout over :meth:`predict` (a test keeps them equal)."""

    name: str
    needs_map: bool  # read the online map (the loop then renders and maps every step)
    layers: list[str]  # the map layers it reads

    def set_map(self, local: LocalMap) -> None: ...

    def predict(self, wx: Tensor, wy: Tensor, velocity: Tensor, command: Tensor) -> Prediction:
        """Wheel points (K, 4) x and y, state velocity (K, 2) = (vx, wz), command (K, 2)."""
        ...

    def risk(self, s2: Tensor, unseen: Tensor, s2_epi: Tensor) -> Tensor:
        """Variance ratio r (...) of predicted total and epistemic variances (..., 2) and unseen
        fractions f (...): the cost's variance term (:mod:`ctl_data.nav.mppi`)."""
        ...


def check_inputs(v_columns: list[str], where: str, allow_ratio: bool) -> None:
    """Refuse state inputs a rollout cannot give (module docstring)."""
    unknown = [c for c in v_columns if c not in ROLLOUT_INPUTS]
    if unknown:
        raise CheckpointError(f"{where}: state input(s) {', '.join(unknown)} cannot be given "
                              f"in a rollout (known: {', '.join(ROLLOUT_INPUTS)})")
    pairs = [(a, b) for a, b in (("vx", "v_cmd"), ("wz", "w_cmd"))
             if a in v_columns and b in v_columns]
    if pairs and not allow_ratio:
        both = ", ".join(f"{a} with {b}" for a, b in pairs)
        raise CheckpointError(
            f"{where}: trained on the measured velocity beside the command ({both}); in a "
            f"rollout their ratio is the rollout's own last traction, so the model cannot see "
            f"the terrain ahead; train with the paper's inputs (train.v_columns=[vx,wz]) or pass "
            f"--set nav.allow_velocity_ratio=true")


#: How the cost's variance term is measured (``nav.cost.variance``, docs/navigation.md).
VARIANCE_UNITS = ("tau", "epistemic", "relative")


def variance_ratio(s2: Tensor, s2_epi: Tensor, unit: str, scale: float) -> Tensor:
    """r of the cost from total and epistemic variances (..., 2), z-units:

    - ``tau``: max over outputs of s2_ale + s2_epi over ``scale`` = tau, the recall filter's
      threshold (r >= 1 where the filter would call the input unfamiliar);
    - ``epistemic``: max over outputs of s2_epi over tau;
    - ``relative``: (s2_x + s2_z) over ``scale`` = the model's own reference variance.
    """
    if unit == "relative":
        return s2.sum(-1) / scale
    v = s2_epi if unit == "epistemic" else s2
    return v.max(-1).values / scale


class EnsembleTraction:
    """A stage checkpoint's ensemble over the online local map (module docstring).

    ``unit`` (``nav.cost.variance``) says how the risk is measured; its scale is ``tau`` (the
    checkpoint's recall-filter threshold unless given) for ``tau`` and ``epistemic``, and
    ``s2_ref`` (z-units, s2_x + s2_z) for ``relative``: the model's own predictions on its
    training data (:func:`ctl_data.nav.methods.reference_s2`).
    """

    needs_map = True

    def __init__(self, ck: StageCheckpoint, name: str, allow_ratio: bool = False,
                 s2_ref: float = 1.0, unit: str = "tau", tau: float | None = None) -> None:
        cols = ck.columns
        self.name = name
        self.v_columns = list(cols["v_columns"])
        check_inputs(self.v_columns, str(ck.folder), allow_ratio)
        if not (s2_ref > 0 and np.isfinite(s2_ref)):
            raise CheckpointError(f"{ck.folder}: reference variance {s2_ref} must be positive")
        if unit not in VARIANCE_UNITS:
            raise CheckpointError(f"nav.cost.variance {unit!r}: expected one of "
                                  f"{', '.join(VARIANCE_UNITS)}")
        self.s2_ref = float(s2_ref)
        self.unit = unit
        # the per-cell prediction shared with `ctl-train predict-map` (ctl_data.traction_map)
        self.core = MapPredictor(ck)
        tau = self.core.tau if tau is None else tau
        if not (tau > 0 and np.isfinite(tau)):
            raise CheckpointError(f"{ck.folder}: tau {tau} must be positive and finite")
        self.tau = float(tau)
        core = self.core
        self.layers, self.layer_idx = core.layers, core.layer_idx
        self.ens = core.ens
        self.x_mean, self.x_std = core.x_mean, core.x_std
        self.y_mean, self.y_std = core.y_mean, core.y_std
        self.v_src = [(0 if ROLLOUT_INPUTS[c] == "velocity" else 1, 0 if c in ("vx", "v_cmd")
                       else 1) for c in self.v_columns]
        # The state inputs' share of the first layer, z-scoring folded in: per source
        # (velocity, command) a (2, M * H0) matrix, and the constant it adds.
        p = len(self.layer_idx)
        w0 = self.ens.w0
        self.w_src = [torch.zeros(2, w0.shape[1]), torch.zeros(2, w0.shape[1])]
        bias = self.ens.b0[0].clone()
        for i, (src, comp) in enumerate(self.v_src):
            self.w_src[src][comp] += w0[p + i] / self.x_std[p + i]
            bias -= w0[p + i] * (self.x_mean[p + i] / self.x_std[p + i])
        self.v_bias = bias
        self.uses = [any(s == k for s, _ in self.v_src) for k in (0, 1)]
        self.local: LocalMap | None = None
        self._head_bias: Tensor | None = None
        self.unseen_r = 0.0
        self.cell_r = torch.zeros(0)  # r of each seen cell of the map (four wheels on it)
        self.cell_xy = np.zeros((0, 2))  # their centres

    def set_map(self, local: LocalMap) -> None:
        """Take the map: z-score it once per phi column (unseen cells: 0, the mean), build the
        fused rollout's first-layer tables, and price unseen cells (:meth:`risk`)."""
        self.local = local
        self.z_map = self.core.z_map(local)  # (P, n)
        # Per wheel w, cell c: phi's share of the first layer read from that wheel's cell; the
        # first layer's constant in wheel 0's block (every state reads one cell per wheel).
        n = local.n_cells
        tables, const = self.core.wheel_tables(self.z_map, self.ens.w0)
        tables[0] += self.v_bias + const
        self.table = tables.reshape(4 * n, -1).contiguous()  # (4 n, M * H0)
        self.unseen_cell = (~local.seen).float().repeat(4) / 4.0  # (4 n,)
        self.wheel_base = torch.arange(4) * n
        # Unseen cells are priced as the most uncertain seen cell of this map: the model's
        # relative variance with all four wheels on it, state inputs at their training mean.
        seen = local.seen.nonzero().flatten()
        p = len(self.layer_idx)
        v_mean = self.x_mean[p:].expand(len(seen), -1)  # z-scored: 0
        cell = self.core.predict(self.z_map, seen[:, None].expand(-1, 4), v_mean)
        self.cell_mu = cell.mu  # (seen, 2) label units
        self.cell_r = variance_ratio(cell.s2, cell.s2_epi, self.unit, self.scale)  # (seen,)
        self.cell_xy = local.centres(seen)
        self.unseen_r = float(self.cell_r.max()) if len(seen) else 0.0

    @property
    def scale(self) -> float:
        """What r divides by: tau, or the reference variance (``relative``)."""
        return self.s2_ref if self.unit == "relative" else self.tau

    @staticmethod
    def moments(mu_m: Tensor, s2_m: Tensor) -> tuple[Tensor, Tensor]:
        """Per-member (M, ...) -> mean and total variance (aleatoric + epistemic), z-units
        (:func:`ctl_data.train.ensemble.ensemble_moments`)."""
        mu = mu_m.mean(0)
        return mu, s2_m.mean(0) + ((mu_m - mu) ** 2).mean(0)

    @staticmethod
    def moments3(mu_m: Tensor, s2_m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`moments`, with the epistemic part (1/M, the trainer's convention)."""
        mu = mu_m.mean(0)
        epi = ((mu_m - mu) ** 2).mean(0)
        return mu, s2_m.mean(0) + epi, epi

    def risk(self, s2: Tensor, unseen: Tensor, s2_epi: Tensor) -> Tensor:
        """r (:func:`variance_ratio`), raised towards the map's unseen price where wheels stand
        on unseen cells: r + f max(0, r_unseen - r) (docs/navigation.md)."""
        r = variance_ratio(s2, s2_epi, self.unit, self.scale)
        return r + unseen * (self.unseen_r - r).clamp_(min=0.0)

    @torch.no_grad()
    def predict(self, wx: Tensor, wy: Tensor, velocity: Tensor, command: Tensor) -> Prediction:
        if self.local is None:
            raise RuntimeError("EnsembleTraction.predict before set_map")
        flat = self.local.cells(wx, wy)  # (K, 4)
        seen = self.local.seen[flat]
        src = (velocity, command)
        v = (torch.stack([src[s][:, i] for s, i in self.v_src], 1) if self.v_src
             else torch.zeros(len(flat), 0))
        m = self.core.predict(self.z_map, flat, v)
        return Prediction(m.mu, m.s2, 1.0 - seen.float().mean(1), m.s2_epi)

    def head_bias(self, k: int) -> Tensor:
        """The heads' bias broadcast to K rollouts (M, K, 2 out), contiguous, kept: ``baddbmm``
        copies its bias into the output first, and the copy of a broadcast (M, 1, 2 out) is most
        of the heads' call. The same values, so the same sums."""
        if self._head_bias is None or self._head_bias.shape[1] != k:
            bh = self.ens.bh
            self._head_bias = bh.expand(bh.shape[0], k, bh.shape[2]).contiguous()
        return self._head_bias

    @torch.no_grad()
    def rollout(self, state: Sequence[float], controls: Tensor, offsets: Tensor,
                dt: float) -> Rollouts:
        """The generic rollout (:meth:`ctl_data.nav.mppi.Mppi.rollout`) fused for this model:
        the first layer read from per-cell tables (one ``embedding_bag`` for the four wheels),
        the variance head's softplus and the moments once after the loop. Same maths."""
        if self.local is None:
            raise RuntimeError("EnsembleTraction.rollout before set_map")
        k, t_max = controls.shape[:2]
        ens, out, loc, m_n = self.ens, self.ens.out, self.local, self.ens.members
        x, y, yaw = (torch.full((k,), float(v)) for v in state[:3])
        vel = torch.tensor([float(state[3]), float(state[4])]).expand(k, 2)
        pos = torch.empty(t_max + 1, k, 2)
        mu = torch.empty(t_max, k, 2)
        raw = torch.empty(t_max, m_n, k, 2 * out)  # the heads' outputs, per member
        cells = torch.empty(t_max, k, 4, dtype=torch.long)
        head_bias = self.head_bias(k)
        y_scale = self.y_std / m_n
        pos[0, :, 0], pos[0, :, 1] = x, y
        for t in range(t_max):
            u = controls[:, t]
            c, s = torch.cos(yaw), torch.sin(yaw)
            wx, wy = wheel_points(x, y, c, s, offsets)
            idx = torch.add(loc.cells(wx, wy), self.wheel_base, out=cells[t])
            h = F.embedding_bag(idx, self.table, mode="sum")  # (K, M * H0)
            if self.uses[0]:
                h.addmm_(vel, self.w_src[0])
            if self.uses[1]:
                h.addmm_(u, self.w_src[1])
            # (M, K, H0) as a strided view: the first hidden layer's bmm reads it in place
            h = F.leaky_relu_(h, ens.slope).view(k, m_n, -1).transpose(0, 1)
            for w, b in zip(ens.w, ens.b, strict=True):
                h = F.leaky_relu_(torch.baddbmm(b, h, w), ens.slope)
            o = torch.baddbmm(head_bias, h, ens.wh, out=raw[t])
            m = torch.addcmul(self.y_mean, o.sum(0)[:, :out], y_scale, out=mu[t])
            v = m * u
            x, y, yaw = eq1_step(x, y, yaw, c, s, v[:, 0], v[:, 1], dt)
            pos[t + 1, :, 0], pos[t + 1, :, 1] = x, y
            vel = v
        _, s2, s2_epi = self.moments3(raw[..., :out].transpose(0, 1),
                                      ens.variance(raw[..., out:]).transpose(0, 1))
        unseen = self.unseen_cell[cells].sum(-1)
        return Rollouts(pos, mu, s2, unseen, s2_epi)


class OracleTraction:
    """The simulator's noise-free traction law under the wheels (it knows the true terrain)."""

    needs_map = False
    name = "oracle"

    def __init__(self, world: World, wheelbase: float) -> None:
        self.world, self.wheelbase = world, wheelbase
        self.layers: list[str] = []

    def set_map(self, local: LocalMap) -> None:
        del local  # knows the terrain; reads no map

    def risk(self, s2: Tensor, unseen: Tensor, s2_epi: Tensor) -> Tensor:
        del s2, s2_epi
        return torch.zeros_like(unseen)  # no variance

    @torch.no_grad()
    def predict(self, wx: Tensor, wy: Tensor, velocity: Tensor, command: Tensor) -> Prediction:
        x, y = wx.double().numpy(), wy.double().numpy()
        classes = self.world.class_at(x, y)
        hz = self.world.sample(self.world.ground, x, y)
        slope = ((hz[:, :2].mean(1) - hz[:, 2:].mean(1)) / self.wheelbase)[:, None]
        u = command.double().numpy()
        # The law's v and w are the actuator's; a rollout has no lag: its command stands in.
        lx, lz = traction_law(classes, u[:, :1], u[:, 1:], slope)
        mu_np = np.clip(np.stack([lx.mean(1), lz.mean(1)], 1), *XI_CLIP)  # as the simulator
        mu = torch.from_numpy(mu_np.astype(np.float32))
        k = len(mu)
        return Prediction(mu, torch.zeros(k, 2), torch.zeros(k), torch.zeros(k, 2))


class ConstantTraction:
    """mu = 1, s2 = 0: Eq. 1 with perfect traction."""

    needs_map = False
    name = "constant"

    def __init__(self) -> None:
        self.layers: list[str] = []

    def set_map(self, local: LocalMap) -> None:
        del local

    def risk(self, s2: Tensor, unseen: Tensor, s2_epi: Tensor) -> Tensor:
        del s2, s2_epi
        return torch.zeros_like(unseen)

    def predict(self, wx: Tensor, wy: Tensor, velocity: Tensor, command: Tensor) -> Prediction:
        k = wx.shape[0]
        return Prediction(torch.ones(k, 2), torch.zeros(k, 2), torch.zeros(k),
                          torch.zeros(k, 2))
