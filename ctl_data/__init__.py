"""ctl: continual traversability learning from ground-robot bags, with no ROS installed.

The library behind the ``ctl-data`` and ``ctl-train`` commands. Each stage of the chain is a
module with a typed config and a pure function over arrays; :mod:`ctl_data.extract` owns the
reading, ordering, caching and progress.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
