"""The traction EKF (filterpy's ExtendedKalmanFilter) and an extended RTS smoother over its pass.

State (7): ``[x, y, psi, vx, wz, xi_x, xi_z]``. Prediction with the command ``u = (v, w)`` held
over the step is paper Eq. 1 plus ``vx = xi_x v``, ``wz = xi_z w``; traction is a random walk.
The measurement is the resampled odometry ``x, y, psi, vx, wz`` (H selects those rows; the
yaw innovation is wrapped to [-pi, pi), i.e. the measured yaw is unwrapped against the
prediction). Inside the command dead-band the traction of that axis is unobservable: a
pseudo-measurement ``xi = 1`` with variance ``r_xi`` pulls it home (``deadband_pull``).

Where the random walk enters (``walk_before_motion``, default on): the released code adds Q
after the motion step, so ``vx_k = xi_(k-1) v_k``: the velocity measured at k informs the
traction of the step before, the filter happens to line up with the truth, and the smoother
(consistent with the model) shifts its estimate one step (0.1 s) early. We take the walk first,
``xi_k = xi_(k-1) + nu_k`` and then ``vx_k = xi_k v_k`` (as the label means), by adding the
traction part of Q to P before filterpy's ``predict``; Q of the other states is added after as
usual. The RTS gain ``Pf F^T Pp^-1`` is unchanged (the noise is still independent of x_(k-1)).
On simulated bags this is what makes the smoother beat the filter on xi_x (bench_traction).

Zero-innovation rows (``zero_innovation_rows``, default off): the released code measures all
seven states, feeding the traction rows their own current estimate outside the dead-band. Such a
row carries no information about the terrain, yet every step it shrinks the traction variance
as if ``xi`` had been observed with variance ``r_xi`` (and slightly damps the gain from the
velocity rows). The variance is part of the label (the ensemble is trained on it downstream),
so we leave the fake information out by default; the flag restores the released behaviour.

The filter itself is filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` driven through
its own ``predict`` / ``update``; we only precompute the per-case H and R matrices and keep the
callbacks allocation-free. The smoother is Rauch-Tung-Striebel with the stored Jacobians
``F_k`` and priors: the gains are solved for all steps at once, the backward
recursion is solved by cyclic reduction in batched numpy. These two hold the whole series in
memory; :mod:`ctl_data.traction.smoother` (what the stage runs) gives the same bits in bounded
memory, from :func:`filter_blocks`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg.lapack import dposv as _posv

from ctl_data.config import TractionConfig

N_STATE = 7
XI_X, XI_Z = 5, 6


@dataclass(frozen=True)
class FilterPass:
    """Everything the smoother needs, per state k (k = 0 is the initial state)."""

    x_prior: np.ndarray  # (n, 7)
    p_prior: np.ndarray  # (n, 7, 7)
    x_post: np.ndarray  # (n, 7)
    p_post: np.ndarray  # (n, 7, 7)
    jac: np.ndarray  # (n, 7, 7): F_k, the Jacobian of the step k-1 -> k (identity at k = 0)


class TractionEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the unicycle-with-traction motion model (paper Eq. 1)."""

    # filterpy's attributes (it has no type hints)
    x: np.ndarray
    P: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    S: np.ndarray
    K: np.ndarray
    y: np.ndarray
    z: np.ndarray
    _I: np.ndarray

    def __init__(self, dt: float) -> None:
        super().__init__(dim_x=N_STATE, dim_z=5)
        self.dt = dt

    def predict_x(self, u: tuple[float, float] = (0.0, 0.0)) -> None:
        """Eq. 1, written into ``self.x`` in place (filterpy's predict copies it to x_prior)."""
        v, w = u
        x = self.x
        xx, xz, psi = x[XI_X, 0], x[XI_Z, 0], x[2, 0]
        d = self.dt * xx * v
        x[0, 0] += d * math.cos(psi)
        x[1, 0] += d * math.sin(psi)
        x[2, 0] = psi + self.dt * xz * w
        x[3, 0] = xx * v
        x[4, 0] = xz * w

    def set_jacobian(self, v: float, w: float) -> None:
        """F = d f / d x at the current (posterior) state, written into ``self.F`` in place."""
        f = self.F
        x = self.x[:, 0]
        xx, psi = x[XI_X], x[2]
        c, s = math.cos(psi), math.sin(psi)
        dt = self.dt
        f[0, 2] = -dt * xx * v * s
        f[0, 5] = dt * v * c
        f[1, 2] = dt * xx * v * c
        f[1, 5] = dt * v * s
        f[2, 6] = dt * w
        f[3, 5] = v
        f[4, 6] = w


    def update_rows(self, z: np.ndarray, rows: _Rows) -> None:
        """filterpy's ``update`` for a measurement that selects state rows, made cheap.

        Same gain, state and attributes (``y, S, K, x, P, z``) as
        :meth:`ExtendedKalmanFilter.update` with ``H = rows.h``, ``R = rows.r`` and the wrapped
        yaw residual, without its per-call validation, ``scipy.linalg.inv`` and deep copies
        (half of its time on a 7-state filter): ``S`` is solved by Cholesky (LAPACK ``posv``),
        ``H P`` is a row selection, and the covariance is ``P - K S K^T`` (symmetrised), which
        equals filterpy's Joseph form for this optimal gain (tests check the two agree).
        """
        idx = rows.rows
        p = self.P
        hp = p[idx]  # H P (P symmetric: = (P H^T)^T)
        self.S = s = hp[:, idx] + rows.r
        _, kt, info = _posv(s, hp)
        if info != 0:  # not positive definite (should not happen): general solve
            kt = np.linalg.solve(s, hp)
        self.K = k = kt.T
        y = z - self.x[idx]
        if rows.yaw is not None:
            y[rows.yaw, 0] = _wrap(y[rows.yaw, 0])
        self.y = y
        self.x = self.x + k @ y
        p = p - k @ hp
        self.P = 0.5 * (p + p.T)
        self.z = z.copy()


def jacobian(x: np.ndarray, u: tuple[float, float], dt: float) -> np.ndarray:
    """Analytic F at state ``x`` (7,) and command ``u`` (for tests and the reference)."""
    ekf = TractionEKF(dt)
    ekf.F = _base_jacobian()
    ekf.x = np.asarray(x, float).reshape(N_STATE, 1).copy()
    ekf.set_jacobian(*u)
    return np.array(ekf.F)


def motion(x: np.ndarray, u: tuple[float, float], dt: float) -> np.ndarray:
    """One prediction step of the motion model on state ``x`` (7,)."""
    ekf = TractionEKF(dt)
    ekf.x = np.asarray(x, float).reshape(N_STATE, 1).copy()
    ekf.predict_x(u)
    return np.array(ekf.x[:, 0])


def _base_jacobian() -> np.ndarray:
    f = np.zeros((N_STATE, N_STATE))
    for i in (0, 1, 2, XI_X, XI_Z):
        f[i, i] = 1.0
    return f


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


ALL_MEASURED = (True,) * 5


class _Rows:
    """Measurement matrices for one combination of (observable_x, observable_z) and of the
    motion rows ``x, y, psi, vx, wz`` measured (all of them: the odometry; some: an IMU's yaw
    rate, a GPS speed), with their variances ``r`` (default ``cfg.r``)."""

    def __init__(self, cfg: TractionConfig, obs_x: bool, obs_z: bool,
                 measured: tuple[bool, ...] = ALL_MEASURED,
                 r_motion: tuple[float, ...] | None = None) -> None:
        rows = [i for i in range(5) if measured[i]]
        self.motion: slice | np.ndarray = (slice(0, len(rows)) if rows == list(range(len(rows)))
                                           else np.array(rows, dtype=np.intp))
        self.n_motion = len(rows)
        self.yaw: int | None = rows.index(2) if 2 in rows else None
        r_all = list(r_motion if r_motion is not None else cfg.r)
        r = [r_all[i] for i in rows]
        self.pseudo: list[tuple[int, int, bool]] = []  # (row in z, state, pull to 1?)
        for state, obs in ((XI_X, obs_x), (XI_Z, obs_z)):
            pull = not obs and cfg.deadband_pull
            if pull or (obs and cfg.zero_innovation_rows):
                self.pseudo.append((len(rows), state, pull))
                rows.append(state)
                r.append(cfg.r_xi)
        self.h = np.zeros((len(rows), N_STATE))
        self.h[np.arange(len(rows)), rows] = 1.0
        self.r = np.diag(r)
        self.r_diag = np.array(r)
        self.z = np.zeros((len(rows), 1))
        # a contiguous row set is a slice (a view, ten times cheaper than fancy indexing)
        contiguous = rows == list(range(len(rows)))
        self.rows: slice | np.ndarray = slice(0, len(rows)) if contiguous else np.array(rows)

    def jac(self, x: np.ndarray) -> np.ndarray:
        return self.h

    def hx(self, x: np.ndarray) -> np.ndarray:
        return x[self.rows]

    def residual(self, z: np.ndarray, hx: np.ndarray) -> np.ndarray:
        y = z - hx
        if self.yaw is not None:
            y[self.yaw, 0] = _wrap(y[self.yaw, 0])
        return y


def run_ekf(
    meas: np.ndarray,
    cmd: np.ndarray,
    observable: np.ndarray,
    cfg: TractionConfig,
    reference: bool = False,
    measured: np.ndarray | None = None,
    r_motion: tuple[float, ...] | None = None,
) -> FilterPass:
    """Filter one segment: ``meas`` (n, 5) odometry x, y, psi, vx, wz; ``cmd`` (n, 2) held
    commands (``cmd[k]`` drives the step k-1 -> k); ``observable`` (n, 2) bool per axis.

    ``measured`` (n, 5) bool: which of the five motion rows are measured at each state (None:
    all, the odometry); a row not measured is not in that step's update (an IMU measures the
    yaw rate only, a GPS the speed). ``r_motion``: their variances (None: ``cfg.r``). The
    first state starts from ``meas[0]`` whatever is measured (its pose, its velocities).

    ``reference=True`` calls filterpy's own generic ``update`` (slower; same numbers)."""
    return next(filter_blocks(meas, cmd, observable, cfg, max(len(meas), 1), reference,
                              measured, r_motion))


def filter_blocks(
    meas: np.ndarray,
    cmd: np.ndarray,
    observable: np.ndarray,
    cfg: TractionConfig,
    block: int,
    reference: bool = False,
    measured: np.ndarray | None = None,
    r_motion: tuple[float, ...] | None = None,
) -> Iterator[FilterPass]:
    """:func:`run_ekf`'s pass, ``block`` states at a time (the last block may be shorter): the
    same filter, the same numbers; each block's arrays are new (a consumer may keep them)."""
    n = len(meas)
    dt = 1.0 / cfg.rate_hz
    ekf = TractionEKF(dt)
    q = np.array(cfg.q, dtype=np.float64)
    walk_first = cfg.walk_before_motion
    q_xi = q[[XI_X, XI_Z]].copy()
    if walk_first:  # the traction noise enters through P (below), the rest through Q
        q[[XI_X, XI_Z]] = 0.0
    ekf.Q = np.diag(q)
    ekf.P = np.diag(cfg.p0)
    ekf.x = np.array([*meas[0], 1.0, 1.0]).reshape(N_STATE, 1)
    base = _base_jacobian()
    cases: dict[tuple[bool, ...], _Rows] = {}
    mask = (np.ones((n, 5), bool) if measured is None else np.asarray(measured, bool)).tolist()
    cmd_list = cmd.tolist()
    obs_list = observable.tolist()
    for start in range(0, n, block):
        size = min(block, n - start)
        x_prior = np.empty((size, N_STATE))
        x_post = np.empty((size, N_STATE))
        p_prior = np.empty((size, N_STATE, N_STATE))
        p_post = np.empty((size, N_STATE, N_STATE))
        jac = np.empty((size, N_STATE, N_STATE))
        first = 0
        if start == 0:
            x_prior[0] = x_post[0] = ekf.x[:, 0]
            p_prior[0] = p_post[0] = ekf.P
            jac[0] = np.eye(N_STATE)
            first = 1
        for j in range(first, size):
            k = start + j
            u = cmd_list[k]
            ekf.F = jac[j]  # written in place: the stored Jacobian is the one used
            ekf.F[...] = base
            ekf.set_jacobian(u[0], u[1])
            if walk_first:
                ekf.P[XI_X, XI_X] += q_xi[0]
                ekf.P[XI_Z, XI_Z] += q_xi[1]
            ekf.predict(u=u)
            x_prior[j] = ekf.x[:, 0]
            p_prior[j] = ekf.P
            key = (obs_list[k][0], obs_list[k][1], *mask[k])
            rows = cases.get(key)
            if rows is None:
                rows = cases[key] = _Rows(cfg, key[0], key[1], tuple(mask[k]), r_motion)
            z = rows.z
            z[:rows.n_motion, 0] = meas[k, rows.motion]
            for i, state, pull in rows.pseudo:
                z[i, 0] = 1.0 if pull else ekf.x[state, 0]
            if not len(rows.r_diag):  # nothing measured at this state: the prior stands
                pass
            elif reference:
                ExtendedKalmanFilter.update(ekf, z, rows.jac, rows.hx, R=rows.r,
                                            residual=rows.residual)
            else:
                ekf.update_rows(z, rows)
            x_post[j] = ekf.x[:, 0]
            p_post[j] = ekf.P
        yield FilterPass(x_prior, p_prior, x_post, p_post, jac)


def rts_smooth(fp: FilterPass) -> tuple[np.ndarray, np.ndarray]:
    """Extended RTS smoother: smoothed states (n, 7) and covariances (n, 7, 7).

    With the gain ``C_k = Pf_k F_{k+1}^T Pp_{k+1}^-1`` the backward pass is the affine recursion
    ``xs_k = b_k + C_k xs_{k+1}``, ``Ps_k = A_k + C_k Ps_{k+1} C_k^T`` with
    ``b_k = xf_k - C_k xp_{k+1}`` and ``A_k = Pf_k - C_k Pp_{k+1} C_k^T``, all batched; the
    recursion itself is solved by cyclic reduction (:func:`_backward`).
    """
    n = len(fp.x_post)
    if n < 2:
        return fp.x_post.copy(), fp.p_post.copy()
    pf, pp, f = fp.p_post[:-1], fp.p_prior[1:], fp.jac[1:]
    # P symmetric: C^T = Pp^-1 F Pf, one batched solve for every step.
    gain = np.swapaxes(np.linalg.solve(pp, f @ pf), 1, 2)
    offset = fp.x_post[:-1] - (gain @ fp.x_prior[1:, :, None])[..., 0]
    base = pf - gain @ pp @ np.swapaxes(gain, 1, 2)
    xs, ps = _backward(offset, gain, base, fp.x_post[-1], fp.p_post[-1])
    return np.concatenate([xs, fp.x_post[-1:]]), np.concatenate([ps, fp.p_post[-1:]])


def _backward(
    b: np.ndarray, c: np.ndarray, a: np.ndarray, x_end: np.ndarray, p_end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``x_k = b_k + C_k x_{k+1}``, ``P_k = A_k + C_k P_{k+1} C_k^T`` backwards from
    ``x_m = x_end``, ``P_m = p_end`` (k = 0..m-1).

    Cyclic reduction: fold each pair of steps into one (batched), solve the half-length problem,
    then fill in the skipped steps (batched). log2(m) levels of numpy work instead of a Python
    loop of m small products; short problems use the plain loop.
    """
    m = len(b)
    if m <= 16:
        xs, ps = np.empty_like(b), np.empty_like(a)
        x, p = x_end, p_end
        for k in range(m - 1, -1, -1):
            x = b[k] + c[k] @ x
            p = a[k] + c[k] @ p @ c[k].T
            xs[k], ps[k] = x, p
        return xs, ps
    if m % 2:  # peel the last step so the rest pairs up
        x_last = b[-1] + c[-1] @ x_end
        p_last = a[-1] + c[-1] @ p_end @ c[-1].T
        xs, ps = _backward(b[:-1], c[:-1], a[:-1], x_last, p_last)
        return np.concatenate([xs, x_last[None]]), np.concatenate([ps, p_last[None]])
    ce, co = c[0::2], c[1::2]
    ce_t = np.swapaxes(ce, 1, 2)
    b2 = b[0::2] + (ce @ b[1::2, :, None])[..., 0]
    a2 = a[0::2] + ce @ a[1::2] @ ce_t
    x_even, p_even = _backward(b2, ce @ co, a2, x_end, p_end)
    x_next = np.concatenate([x_even[1:], x_end[None]])  # x_{2i+2}
    p_next = np.concatenate([p_even[1:], p_end[None]])
    x_odd = b[1::2] + (co @ x_next[:, :, None])[..., 0]
    p_odd = a[1::2] + co @ p_next @ np.swapaxes(co, 1, 2)
    xs, ps = np.empty_like(b), np.empty_like(a)
    xs[0::2], xs[1::2] = x_even, x_odd
    ps[0::2], ps[1::2] = p_even, p_odd
    return xs, ps
