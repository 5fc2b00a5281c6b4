"""Domain errors. Each one carries what went wrong and where (file, topic, stamp or key).

The CLI maps any :class:`CtlError` to a single ``error: ...`` line and exit code 1, so the
message must stand on its own: name the thing, say what is wrong, and where possible how to fix it.
"""

from __future__ import annotations


class CtlError(Exception):
    """Base of every error ``ctl`` raises on purpose."""


class ConfigError(CtlError, ValueError):
    """A pipeline or training config is invalid: unknown key, bad value, missing file."""


class BagError(CtlError, OSError):
    """A bag cannot be read: missing, truncated, garbage, or an unsupported format."""


class TopicError(CtlError, KeyError):
    """A topic the pipeline needs is missing from a bag, or has the wrong message type."""

    def __str__(self) -> str:  # KeyError quotes its argument; we want the plain sentence
        return str(self.args[0]) if self.args else ""


class MessageError(CtlError, ValueError):
    """Message content is unusable: NaNs, time jumps, empty clouds, undecodable images."""


class StageError(CtlError, RuntimeError):
    """A stage cannot run on these inputs (e.g. its input topic is absent)."""


class SchemaError(CtlError, ValueError):
    """A table does not match its schema, or was written with an unknown schema version."""


class DatasetError(CtlError, ValueError):
    """A dataset cannot be built or read (empty environment, mixed pipelines, ...)."""


class CheckpointError(CtlError, ValueError):
    """A checkpoint is missing, corrupt, or incompatible with what is asked of it."""


class OutputError(CtlError, OSError):
    """An output cannot be written: a folder where a file goes, an output folder in use by
    another run (its lock), another bag's extraction in the way, no permission."""


class TransformError(StageError):
    """A frame transform cannot be had: frames not connected, a stamp outside the samples, two
    parents or a loop in the tf tree (:mod:`ctl_data.tf`)."""
