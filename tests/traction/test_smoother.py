"""The bounded-memory filter + smoother: the same bits as ``run_ekf`` + ``rts_smooth``."""

from __future__ import annotations

import errno

import numpy as np
import pytest

from ctl_data.config import TractionConfig
from ctl_data.errors import OutputError
from ctl_data.traction import smoother
from ctl_data.traction.filter import rts_smooth, run_ekf
from ctl_data.traction.smoother import BLOCK, filter_and_smooth


def _inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    meas = np.cumsum(rng.normal(size=(n, 5)) * 0.01, axis=0)
    cmd = rng.uniform(-0.5, 0.5, size=(n, 2))
    observable = rng.random((n, 2)) > 0.2
    measured = rng.random((n, 5)) > 0.3  # some motion rows missing (an IMU, a GPS)
    return meas, cmd, observable, measured


def _same_bits(n: int, block: int, measured: bool, smooth: bool = True) -> None:
    meas, cmd, obs, mask = _inputs(n, seed=n)
    cfg = TractionConfig()
    rows = mask if measured else None
    fp = run_ekf(meas, cmd, obs, cfg, measured=rows)
    got = filter_and_smooth(meas, cmd, obs, cfg, smooth=smooth, measured=rows, block=block)
    xs, ps = rts_smooth(fp) if smooth else (fp.x_post, fp.p_post)
    assert np.array_equal(got.x_filt, fp.x_post)
    assert np.array_equal(got.var_filt, np.diagonal(fp.p_post, axis1=1, axis2=2))
    assert np.array_equal(got.x_smooth, xs)
    assert np.array_equal(got.var_smooth, np.diagonal(ps, axis1=1, axis2=2))


@pytest.mark.parametrize("block", [2, 6])
def test_blocked_out_of_core_smoother_is_the_same_bits(block: int) -> None:
    # block 2 or 6: every level above 16 steps on file, odd levels peeled, tiny and odd sizes
    for n in [1, 2, 3, 4, 16, 17, 18, 19, 33, 34, 65, 100, 257, 301]:
        _same_bits(n, block, measured=n % 2 == 1)


def test_default_block_past_one_block_is_the_same_bits() -> None:
    _same_bits(BLOCK + 37, BLOCK, measured=False)


def test_filter_only_is_the_filter_pass() -> None:
    _same_bits(41, 4, measured=True, smooth=False)


def test_block_must_be_even() -> None:
    meas, cmd, obs, _ = _inputs(5, 0)
    with pytest.raises(ValueError, match="block must be even and >= 2, got 3"):
        filter_and_smooth(meas, cmd, obs, TractionConfig(), block=3)


def test_a_full_temporary_folder_is_one_line_naming_it(monkeypatch: pytest.MonkeyPatch) -> None:
    def full(self: object, a: np.ndarray) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(smoother._Rows, "append", full)
    meas, cmd, obs, _ = _inputs(40, 0)
    with pytest.raises(OutputError, match=r"cannot write the traction smoother's temporary "
                       r"file: no space left on the device .*TMPDIR"):
        filter_and_smooth(meas, cmd, obs, TractionConfig(), block=4)
