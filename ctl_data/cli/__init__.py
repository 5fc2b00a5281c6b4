"""Command-line entry points: ``ctl-data`` (bags -> datasets, :mod:`ctl_data.cli.data`) and
``ctl-train`` (models, :mod:`ctl_data.cli.train`); what they share is in :mod:`ctl_data.cli.app`.

Every command takes ``-v``/``-q`` (before or after its name). Tests drive ``data_app`` and
``train_app`` in-process with ``typer.testing.CliRunner``.
"""

from ctl_data.cli.data import data_app
from ctl_data.cli.train import train_app

__all__ = ["data_app", "train_app"]
