"""The EKF + RTS smoother of :mod:`ctl_data.traction.filter` in bounded memory, the same bits.

:func:`filter_and_smooth` is :func:`~ctl_data.traction.filter.run_ekf` followed by
:func:`~ctl_data.traction.filter.rts_smooth`, keeping only what the traction stage reads: the
filtered and the smoothed states and their variances (the covariances' diagonals), 224 bytes a
state. A segment longer than ``block`` states never has its whole series in memory: the filter
pass goes, ``block`` states at a time, to anonymous temporary files (plain reads and writes, no
mmap, whose resident pages would count in the process's memory), the smoother's gains are
computed block by block from it, and the cyclic reduction runs level by level from file to file.
Each level is the same batched numpy expression as :func:`~ctl_data.traction.filter._backward`
on the same operand layouts, applied to a block of it instead of the whole: every matrix of the
batch is computed on its own, so the results are the same bits (tests check ``array_equal``
against the in-memory pair). A level at or under ``block`` states is read back and solved by
``_backward`` itself, as the in-memory recursion does at that point.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import dataclass
from typing import cast

import numpy as np

from ctl_data.atomic import no_space
from ctl_data.config import TractionConfig
from ctl_data.errors import OutputError
from ctl_data.traction.filter import N_STATE, _backward, filter_blocks, rts_smooth, run_ekf

BLOCK = 2048  # states a block: about 2.6 MB of the filter pass, ~10 MB at the smoother's peak
_SMALL = 16  # _backward's plain-loop length: the out-of-core levels start above it


@dataclass(frozen=True)
class Smoothed:
    """Per state: the filtered and smoothed state (n, 7) and their variances (n, 7)."""

    x_filt: np.ndarray
    var_filt: np.ndarray
    x_smooth: np.ndarray
    var_smooth: np.ndarray


def filter_and_smooth(
    meas: np.ndarray,
    cmd: np.ndarray,
    observable: np.ndarray,
    cfg: TractionConfig,
    smooth: bool = True,
    measured: np.ndarray | None = None,
    r_motion: tuple[float, ...] | None = None,
    block: int = BLOCK,
) -> Smoothed:
    """``run_ekf`` (arguments as there) and, with ``smooth``, ``rts_smooth``: bit for bit their
    ``x_post``, ``diag(p_post)``, ``xs``, ``diag(ps)`` (without ``smooth`` the smoothed arrays
    repeat the filtered ones), in memory bounded by ``block`` (even, >= 2) beyond the result.

    Raises:
        OutputError: the temporary folder is full (one line naming it).
    """
    if block < 2 or block % 2:
        raise ValueError(f"filter_and_smooth: block must be even and >= 2, got {block}")
    n = len(meas)
    if n <= max(block, _SMALL):  # one block: the in-memory pair itself
        fp = run_ekf(meas, cmd, observable, cfg, measured=measured, r_motion=r_motion)
        x_filt, var_filt = fp.x_post, _diag(fp.p_post)
        if not smooth:
            return Smoothed(x_filt, var_filt, x_filt, var_filt)
        xs, ps = rts_smooth(fp)
        return Smoothed(x_filt, var_filt, xs, _diag(ps))
    try:
        return _out_of_core(meas, cmd, observable, cfg, smooth, measured, r_motion, block)
    except OSError as err:
        if no_space(err):
            raise OutputError(f"{tempfile.gettempdir()}: cannot write the traction smoother's "
                              "temporary file: no space left on the device (free some, or set "
                              "TMPDIR to a folder with room)") from err
        raise


def _diag(p: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.diagonal(p, axis1=1, axis2=2))


class _Rows:
    """Rows of one shape (float64), appended in order and read back by range, in an anonymous
    temporary file (gone when closed or when the process ends)."""

    def __init__(self, shape: tuple[int, ...], transposed: bool = False) -> None:
        self.shape = shape
        self.transposed = transposed  # rows stored as M^T, read back as the view M (see read)
        self.row_bytes = 8 * int(np.prod(shape))
        self.rows = 0
        self._file = cast(io.BufferedRandom,
                          tempfile.TemporaryFile(prefix="ctl-smooth-"))  # noqa: SIM115

    def append(self, a: np.ndarray) -> None:
        self._file.seek(self.rows * self.row_bytes)
        self._file.write(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        self.rows += len(a)

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, *self.shape))
        self._file.seek(start * self.row_bytes)
        got = self._file.readinto(out.reshape(-1).data.cast("B")) if out.size else 0
        if got != out.nbytes:  # a bug of this module, not bad input
            raise RuntimeError(f"smoother temporary file: read {got} of {out.nbytes} bytes")
        # the gains are the transposes of a solve's result: the same strides as in memory
        return np.swapaxes(out, 1, 2) if self.transposed else out

    def close(self) -> None:
        self._file.close()


@dataclass
class _Level:
    """One problem ``x_k = b_k + C_k x_{k+1}``, ``P_k = A_k + C_k P_{k+1} C_k^T`` on file."""

    b: _Rows
    c: _Rows
    a: _Rows

    @classmethod
    def new(cls, gains_transposed: bool = False) -> _Level:
        vec, mat = (N_STATE,), (N_STATE, N_STATE)
        return cls(_Rows(vec), _Rows(mat, gains_transposed), _Rows(mat))

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.b.read(start, stop), self.c.read(start, stop), self.a.read(start, stop)

    def close(self) -> None:
        for rows in (self.b, self.c, self.a):
            rows.close()


def _out_of_core(meas: np.ndarray, cmd: np.ndarray, observable: np.ndarray,
                 cfg: TractionConfig, smooth: bool, measured: np.ndarray | None,
                 r_motion: tuple[float, ...] | None, block: int) -> Smoothed:
    n = len(meas)
    x_filt, var_filt = np.empty((n, N_STATE)), np.empty((n, N_STATE))
    names = ("x_prior", "p_prior", "x_post", "p_post", "jac")
    vec, mat = (N_STATE,), (N_STATE, N_STATE)
    store = {k: _Rows(vec if k.startswith("x_") else mat) for k in names} if smooth else {}
    try:
        start = 0
        for fp in filter_blocks(meas, cmd, observable, cfg, block, measured=measured,
                                r_motion=r_motion):
            stop = start + len(fp.x_post)
            x_filt[start:stop], var_filt[start:stop] = fp.x_post, _diag(fp.p_post)
            for k, rows in store.items():
                rows.append(getattr(fp, k))
            start = stop
        if not smooth:
            return Smoothed(x_filt, var_filt, x_filt, var_filt)
        level, p_end = _gains(store, n, block)
    finally:
        for rows in store.values():
            rows.close()
    x_end = x_filt[-1]
    try:
        sol_x, sol_p = _solve(level, n - 1, x_end, p_end, block)
    finally:
        level.close()
    x_smooth, var_smooth = np.empty((n, N_STATE)), np.empty((n, N_STATE))
    for s in range(0, n - 1, block):
        e = min(s + block, n - 1)
        x_smooth[s:e], var_smooth[s:e] = sol_x.read(s, e), _diag(sol_p.read(s, e))
    sol_x.close()
    sol_p.close()
    x_smooth[-1], var_smooth[-1] = x_filt[-1], var_filt[-1]
    return Smoothed(x_filt, var_filt, x_smooth, var_smooth)


def _gains(store: dict[str, _Rows], n: int, block: int) -> tuple[_Level, np.ndarray]:
    """``rts_smooth``'s gains, offsets and bases, block by block: the level-0 problem (and the
    last posterior covariance, where its recursion starts)."""
    level = _Level.new(gains_transposed=True)
    m = n - 1
    p_end = np.empty((N_STATE, N_STATE))
    for s in range(0, m, block):
        e = min(s + block, m)
        x_post, p_post = store["x_post"].read(s, e), store["p_post"].read(s, e + 1)
        x_prior, p_prior = store["x_prior"].read(s + 1, e + 1), store["p_prior"].read(s + 1, e + 1)
        f = store["jac"].read(s + 1, e + 1)
        pf, pp = p_post[:-1], p_prior
        # P symmetric: C^T = Pp^-1 F Pf; stored as solved, read back as the view C (as there)
        gain_t = np.linalg.solve(pp, f @ pf)
        gain = np.swapaxes(gain_t, 1, 2)
        level.b.append(x_post - (gain @ x_prior[:, :, None])[..., 0])
        level.c.append(gain_t)
        level.a.append(pf - gain @ pp @ np.swapaxes(gain, 1, 2))
        p_end = p_post[-1].copy()
    return level, p_end


def _solve(level: _Level, m: int, x_end: np.ndarray, p_end: np.ndarray,
           block: int) -> tuple[_Rows, _Rows]:
    """``_backward`` of the first ``m`` steps of ``level`` from ``x_end, p_end``, its solution
    (m states and covariances) on file; each branch is ``_backward``'s, in blocks."""
    vec, mat = (N_STATE,), (N_STATE, N_STATE)
    if m <= max(block, _SMALL):  # what _backward does from here on, in memory
        xs, ps = _backward(*level.read(0, m), x_end, p_end)
        sol_x, sol_p = _Rows(vec), _Rows(mat)
        sol_x.append(xs)
        sol_p.append(ps)
        return sol_x, sol_p
    if m % 2:  # peel the last step so the rest pairs up
        b, c, a = level.read(m - 1, m)
        x_last = b[-1] + c[-1] @ x_end
        p_last = a[-1] + c[-1] @ p_end @ c[-1].T
        sol_x, sol_p = _solve(level, m - 1, x_last, p_last, block)
        sol_x.append(x_last[None])
        sol_p.append(p_last[None])
        return sol_x, sol_p
    half = _Level.new()  # fold each pair of steps into one
    try:
        for s in range(0, m, block):  # block is even: every block holds whole pairs
            b, c, a = level.read(s, min(s + block, m))
            ce, co = c[0::2], c[1::2]
            ce_t = np.swapaxes(ce, 1, 2)
            half.b.append(b[0::2] + (ce @ b[1::2, :, None])[..., 0])
            half.a.append(a[0::2] + ce @ a[1::2] @ ce_t)
            half.c.append(ce @ co)
        even_x, even_p = _solve(half, m // 2, x_end, p_end, block)
    finally:
        half.close()
    sol_x, sol_p = _Rows(vec), _Rows(mat)
    for s in range(0, m, block):  # fill in the skipped steps
        e = min(s + block, m)
        i0, i1 = s // 2, e // 2
        b, c, a = level.read(s, e)
        co = c[1::2]
        x_even, p_even = even_x.read(i0, i1), even_p.read(i0, i1)
        if i1 < m // 2:
            x_next, p_next = even_x.read(i0 + 1, i1 + 1), even_p.read(i0 + 1, i1 + 1)
        else:  # x_{2i+2} of the last pair is x_end
            x_next = np.concatenate([even_x.read(i0 + 1, i1), x_end[None]])
            p_next = np.concatenate([even_p.read(i0 + 1, i1), p_end[None]])
        x_odd = b[1::2] + (co @ x_next[:, :, None])[..., 0]
        p_odd = a[1::2] + co @ p_next @ np.swapaxes(co, 1, 2)
        xs, ps = np.empty_like(b), np.empty_like(a)
        xs[0::2], xs[1::2] = x_even, x_odd
        ps[0::2], ps[1::2] = p_even, p_odd
        sol_x.append(xs)
        sol_p.append(ps)
    even_x.close()
    even_p.close()
    return sol_x, sol_p
