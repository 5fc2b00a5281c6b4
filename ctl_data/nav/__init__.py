"""Closed-loop navigation in the simulator with a learned traction model (paper IV.F, Table IV).

- :mod:`~ctl_data.nav.config`: :class:`NavConfig` (MPPI, cost weights, scenarios, loop);
- :mod:`~ctl_data.nav.rollout`: Eq. 1 mean propagation and wheel contacts, batched in torch;
- :mod:`~ctl_data.nav.models`: what the controller asks of traction: a checkpoint's ensemble
  over the online map, the oracle, the constant;
- :mod:`~ctl_data.nav.mppi`: the sampling MPC;
- :mod:`~ctl_data.nav.scenarios`: start/goal pairs on the park's asphalt across its grass;
- :mod:`~ctl_data.nav.loop`: one trial: physics, sensors, online mapping, control at 10 Hz;
- :mod:`~ctl_data.nav.methods`: what is driven: checkpoints over their own online map, the
  references;
- :mod:`~ctl_data.nav.jobs`: one trial as an executor job (local pool or Ray);
- :mod:`~ctl_data.nav.run`: ``ctl-train navigate``;
- :mod:`~ctl_data.nav.results`: its scores and the ``nav.json`` model;
- :mod:`~ctl_data.nav.stats`, :mod:`~ctl_data.nav.table`: Table IV over seeds and trials with
  intervals, paired tests, the ranking;
- :mod:`~ctl_data.nav.report`, :mod:`~ctl_data.nav.writing`: ``nav.md`` and the figures, and
  the writing of the run's files.

See ``docs/navigation.md``.
"""

from ctl_data.nav.config import NavConfig, build_nav_config
from ctl_data.nav.run import NavRequest, navigate

__all__ = ["NavConfig", "NavRequest", "build_nav_config", "navigate"]
