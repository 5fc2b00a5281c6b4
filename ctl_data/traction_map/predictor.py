"""A stage checkpoint's ensemble over a local map: the one per-cell prediction code path.

Both ``ctl-train predict-map`` (:mod:`ctl_data.traction_map.layers`: a map of predicted
traction for a person and a planner) and navigate's cost (:class:`ctl_data.nav.models.
EnsembleTraction`) read phi through :class:`LocalMap` and predict with :class:`MapPredictor`:

- :class:`LocalMap`: a snapshot's layers as flat tensors for batched nearest-cell lookups;
- :class:`MemberStack`: the ensemble's forward for inference on one shared batch;
- :class:`MapPredictor`: z-scores a map once per phi column (:meth:`~MapPredictor.z_map`),
  builds the inputs of K placements of the four wheels (:meth:`~MapPredictor.inputs`: the phi of
  each wheel's cell, the state inputs in the checkpoint's ``v_columns`` order) and returns the
  ensemble's moments (:class:`WheelMoments`: the mean in label units, aleatoric and epistemic
  variance in the z-scored target units of stage 1), and which of them the recall filter's tau
  would call unfamiliar (:meth:`~MapPredictor.unfamiliar`: max over outputs of s2_ale + s2_epi
  at or above tau, docs/method.md section 6).

A wheel on an unseen cell (not ``is_valid``, a read layer NaN, or outside the map) reads 0 in
z-units, the training mean; the caller decides what that is worth (navigate prices it, the
traction map leaves such placements empty). A relative layer (``<base>_rel``, the four wheels'
values less their mean, :data:`ctl_data.layout.RELATIVE_SUFFIX`) counts an unseen wheel's
``<base>`` as the mean of the map's seen cells (so the relative values stay linear in the four
cells and the fused rollout's tables hold them, :meth:`MapPredictor.wheel_tables`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from ctl_data.errors import CheckpointError
from ctl_data.layout import WHEELS, is_relative, layer_base
from ctl_data.maps.snapshots import Snapshot
from ctl_data.train.checkpoints import StageCheckpoint
from ctl_data.train.ensemble import VectorEnsemble


class LocalMap:
    """A local map as flat tensors for batched lookups (the snapshot layout and its nearest-cell
    convention, :meth:`ctl_data.maps.snapshots.Snapshot.lookup`), padded by one unseen cell of
    value 0 on every side: a point outside the map is clamped onto that border, so it reads
    unseen, as the snapshot's outside is."""

    def __init__(self, snap: Snapshot, layers: list[str]) -> None:
        missing = [n for n in layers if n not in snap.layers]
        if missing:
            raise CheckpointError(f"the online map has no layer(s) {', '.join(missing)} the "
                                  f"model reads (it has: {', '.join(snap.layers)})")
        self.cx, self.cy, self.res = snap.center_x, snap.center_y, snap.resolution
        self.rows, self.cols = snap.rows, snap.cols
        vals = np.stack([snap.layers[n] for n in layers]).astype(np.float32)
        seen = (snap.layers["is_valid"] > 0.5) & np.isfinite(vals).all(0)
        vals = np.pad(np.where(seen, vals, 0.0), ((0, 0), (1, 1), (1, 1)))
        self.values = torch.from_numpy(vals.reshape(len(layers), -1).astype(np.float32))
        self.seen = torch.from_numpy(np.pad(seen, 1).reshape(-1))  # ((rows + 2) (cols + 2),)
        self.n_cells = int(self.seen.numel())
        self.snapshot = snap

    def cells(self, wx: Tensor, wy: Tensor) -> Tensor:
        """Flat (padded) cell index of points (any shape); a border cell where outside."""
        c = torch.floor((wx - self.cx) / self.res + self.cols / 2).clamp_(-1, self.cols)
        r = torch.floor((wy - self.cy) / self.res + self.rows / 2).clamp_(-1, self.rows)
        return (r.add_(1).mul_(self.cols + 2).add_(c).add_(1)).long()

    def centres(self, flat: Tensor) -> np.ndarray:
        """Centres (N, 2) of flat (padded) cells, the snapshot's nearest-cell convention."""
        f = flat.numpy()
        r, c = f // (self.cols + 2) - 1, f % (self.cols + 2) - 1
        return np.stack([self.cx + (c + 0.5 - self.cols / 2) * self.res,
                         self.cy + (r + 0.5 - self.rows / 2) * self.res], 1)

    def inner(self) -> Tensor:
        """Flat (padded) index of every cell of the map itself, row-major (rows * cols,)."""
        r = torch.arange(1, self.rows + 1)[:, None] * (self.cols + 2)
        return (r + torch.arange(1, self.cols + 1)[None, :]).reshape(-1)

    def lookup(self, wx: Tensor, wy: Tensor) -> tuple[Tensor, Tensor]:
        """Layer values (L, *shape) and seen mask (*shape) at points; outside = unseen."""
        flat = self.cells(wx, wy)
        return self.values[:, flat], self.seen[flat]


def phi_layout(phi_columns: list[str]) -> tuple[list[str], list[int], list[int], list[bool]]:
    """Map layers read, and per phi column (``phi_<wheel>_<layer>``) its map layer's index, its
    wheel's index and whether it is relative (``<base>_rel`` reads ``<base>``, with all four
    wheels in phi)."""
    layers: list[str] = []
    li, wi, rel = [], [], []
    wheels: dict[str, set[str]] = {}
    for col in phi_columns:
        parts = col.split("_", 2)
        if len(parts) != 3 or parts[0] != "phi" or parts[1] not in WHEELS:
            raise CheckpointError(f"phi column {col!r} is not phi_<wheel>_<layer> with a wheel "
                                  f"of {', '.join(WHEELS)}")
        base = layer_base(parts[2])
        if base not in layers:
            layers.append(base)
        li.append(layers.index(base))
        wi.append(WHEELS.index(parts[1]))
        rel.append(is_relative(parts[2]))
        wheels.setdefault(parts[2], set()).add(parts[1])
    partial = [name for name, w in wheels.items() if is_relative(name) and len(w) != len(WHEELS)]
    if partial:
        raise CheckpointError(f"relative layer(s) {', '.join(partial)} need a phi column for "
                              f"each of the wheels {', '.join(WHEELS)}")
    return layers, li, wi, rel


class MemberStack:
    """A :class:`~ctl_data.train.ensemble.VectorEnsemble`'s forward for inference on one shared
    batch, faster on a CPU: the first layer of all members as one matmul, the two heads as one
    bmm, activations in place. Same maths (a test keeps the two equal)."""

    def __init__(self, ens: VectorEnsemble) -> None:
        m = ens.members
        self.members, self.out = m, ens.out_dim
        self.slope, self.min_var = ens.negative_slope, ens.min_variance
        w0, b0 = ens.weights[0].detach(), ens.biases[0].detach()
        self.w0 = w0.permute(1, 0, 2).reshape(w0.shape[1], -1).contiguous()  # (D, M * H0)
        self.b0 = b0.permute(1, 0, 2).reshape(1, -1).contiguous()
        self.w = [w.detach().contiguous() for w in list(ens.weights)[1:]]
        self.b = [b.detach().contiguous() for b in list(ens.biases)[1:]]
        self.wh = torch.cat([ens.w_mu, ens.w_var], -1).detach().contiguous()
        self.bh = torch.cat([ens.b_mu, ens.b_var], -1).detach().contiguous()

    @torch.no_grad()
    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x`` (B, D) -> per-member mu, s2 (M, B, out)."""
        k = x.shape[0]
        h = torch.addmm(self.b0, x, self.w0).view(k, self.members, -1).transpose(0, 1)
        h = F.leaky_relu_(h.contiguous(), self.slope)
        for w, b in zip(self.w, self.b, strict=True):
            h = torch.bmm(h, w)
            h += b
            F.leaky_relu_(h, self.slope)
        o = torch.baddbmm(self.bh, h, self.wh)
        return o[..., :self.out], self.variance(o[..., self.out:])

    def variance(self, raw: Tensor) -> Tensor:
        """The variance head's output -> s2 (softplus on a contiguous copy: much faster on a
        CPU than on the strided half of the heads' output)."""
        return F.softplus(raw.contiguous()) + self.min_var


@dataclass
class WheelMoments:
    """The ensemble at K placements (Eq. 3): the mean ``mu`` (K, out) in label units, and in
    the z-scored target units of stage 1 the mean ``mu_z``, the aleatoric ``s2_ale`` (the mean
    of the members' variances) and the epistemic ``s2_epi`` (the population variance of their
    means), (K, out) each."""

    mu: Tensor
    mu_z: Tensor
    s2_ale: Tensor
    s2_epi: Tensor

    @property
    def s2(self) -> Tensor:
        """Total variance s2_ale + s2_epi (z-units)."""
        return self.s2_ale + self.s2_epi


class MapPredictor:
    """A stage checkpoint's ensemble over local maps (module docstring).

    ``layers``: the map layers its phi reads; ``layer_idx``, ``wheel_idx`` (P,): per phi column
    its layer (index into ``layers``) and wheel (index into :data:`~ctl_data.layout.WHEELS`);
    ``v_columns``: its state inputs, in order; ``tau``: its recall filter's threshold
    (``train.method.tau``, z-units).
    """

    def __init__(self, ck: StageCheckpoint) -> None:
        cols = ck.columns
        self.v_columns = list(cols["v_columns"])
        self.label_columns = list(cols["label_columns"])
        self.layers, li, wi, rel = phi_layout(list(cols["phi_columns"]))
        self.layer_idx, self.wheel_idx = torch.tensor(li), torch.tensor(wi)
        self.relative = torch.tensor(rel, dtype=torch.bool)  # (P,)
        # a relative column's value under the four wheels (K, 4) -> its own wheel's less the
        # mean: the (P, 4) coefficients (delta_wu - 1/4) of each column's four reads
        eye = torch.eye(len(WHEELS))[self.wheel_idx]
        self.rel_coef = torch.where(self.relative[:, None], eye - 1.0 / len(WHEELS), eye)
        self.ens = MemberStack(ck.ensemble)
        n = ck.norm
        self.x_mean, self.x_std = torch.from_numpy(n.x_mean), torch.from_numpy(n.x_std)
        self.y_mean, self.y_std = torch.from_numpy(n.y_mean), torch.from_numpy(n.y_std)
        self.tau = float(ck.config.method.tau)

    def z_map(self, local: LocalMap) -> Tensor:
        """The map once per phi column (P, n cells): an absolute column z-scored, unseen cells 0
        (the mean); a relative one its base less the mean of the map's seen cells (unseen: 0),
        over the column's std: :meth:`inputs` subtracts the four wheels' mean and the column's
        mean (the datum cancels in the difference)."""
        p = len(self.layer_idx)
        raw = local.values[self.layer_idx]
        n_seen = local.seen.sum()
        fill = torch.where(local.seen, raw, torch.zeros_like(raw)).sum(1, keepdim=True)
        fill = fill / n_seen.clamp(min=1)
        z = (raw - torch.where(self.relative[:, None], fill, self.x_mean[:p, None]))
        z = z / self.x_std[:p, None]
        return torch.where(local.seen, z, torch.zeros_like(z))

    def rel_offset(self) -> Tensor:
        """What a relative column subtracts after its four reads are combined (P,): its mean
        over its std; 0 for an absolute column (z_map has subtracted its mean)."""
        p = len(self.layer_idx)
        return torch.where(self.relative, self.x_mean[:p] / self.x_std[:p], 0.0)

    def inputs(self, z_map: Tensor, flat: Tensor, v: Tensor) -> Tensor:
        """The z-scored inputs (K, D) of K placements: ``flat`` (K, 4) the (padded) cell of each
        wheel (:meth:`LocalMap.cells`), ``v`` (K, V) the state inputs in ``v_columns`` order,
        physical units."""
        p = len(self.layer_idx)
        z_phi = torch.gather(z_map, 1, flat[:, self.wheel_idx].T).T  # (K, P)
        if bool(self.relative.any()):
            cols = self.relative.nonzero().flatten()
            reads = z_map[cols][:, flat]  # (R, K, 4): each relative column at the four wheels
            comb = (reads * self.rel_coef[cols][:, None, :]).sum(-1)  # (R, K)
            z_phi[:, cols] = comb.T - self.rel_offset()[cols]
        z_v = (v - self.x_mean[p:]) / self.x_std[p:]
        return torch.cat([z_phi, z_v], 1)

    def wheel_tables(self, z_map: Tensor, w0: Tensor) -> tuple[Tensor, Tensor]:
        """phi's share of a linear first layer ``w0`` (D, H), per wheel and cell: tables
        (4, n, H) and a constant (H,), so that the share at a placement is the sum of its four
        wheels' rows plus the constant (relative columns are linear in the four cells:
        coefficients :attr:`rel_coef`)."""
        p, n = len(self.layer_idx), z_map.shape[1]
        tables = torch.zeros(len(WHEELS), n, w0.shape[1])
        for u in range(len(WHEELS)):
            coef = self.rel_coef[:, u]  # (P,): how much each column takes from wheel u's cell
            rows = coef.nonzero().flatten()
            if len(rows):
                tables[u] = z_map[rows].T @ (coef[rows, None] * w0[rows])
        const = -(self.rel_offset()[:, None] * w0[:p]).sum(0)
        return tables, const

    @torch.no_grad()
    def moments(self, x: Tensor) -> WheelMoments:
        """The ensemble's moments at z-scored inputs ``x`` (K, D)."""
        mu_m, s2_m = self.ens(x)
        mu_z = mu_m.mean(0)
        s2_ale, s2_epi = s2_m.mean(0), ((mu_m - mu_z) ** 2).mean(0)
        return WheelMoments(torch.addcmul(self.y_mean, mu_z, self.y_std), mu_z, s2_ale, s2_epi)

    def predict(self, z_map: Tensor, flat: Tensor, v: Tensor) -> WheelMoments:
        """:meth:`moments` of :meth:`inputs`: the four wheels of K placements on a map."""
        return self.moments(self.inputs(z_map, flat, v))

    def unfamiliar(self, m: WheelMoments) -> Tensor:
        """Placements (K,) the recall filter would drop: max over outputs of s2_ale + s2_epi
        (z-units) not below tau (:func:`ctl_data.train.recall.tau_filter` keeps ``< tau``)."""
        return ~(m.s2.max(-1).values < self.tau)

    def label_variance(self, s2_z: Tensor) -> Tensor:
        """A variance (..., out) in z-units -> label units (times y_std^2)."""
        return s2_z * self.y_std ** 2
