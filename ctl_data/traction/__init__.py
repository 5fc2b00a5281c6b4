"""Traction labels (method.md section 1): odometry + commands -> EKF + RTS smoother -> states table.

- :mod:`~ctl_data.traction.estimator`: :func:`estimate_traction`, a pure function over the
  arrays the orchestrator decoded from a bag (``ctl_data.extract``), and its states table
  (``schemas/states.json``);
- :mod:`~ctl_data.traction.inputs`: how bad input is handled (NaN rows, out-of-order stamps,
  clock resets, gaps, stale commands);
- :mod:`~ctl_data.traction.filter`: the EKF and the RTS smoother.
"""

from ctl_data.traction.estimator import TractionResult, TractionSections, estimate_traction

__all__ = ["TractionResult", "TractionSections", "estimate_traction"]
