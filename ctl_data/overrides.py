"""The one base of config sections, the one ``--set dotted.key=value`` engine and the one
pydantic error formatter.

Used by the pipeline config (keys as in the YAML: ``traction.r_xi=5``) and by the train config
(keys under ``train.``: ``train.method.tau=2.0``). A value is parsed as YAML (``5`` is an int,
``[1, 2]`` a list, ``null`` None). An override is checked against the model's fields as it is
applied, so an unknown key is named with the keys known at that level; a bad value is named by
the validation that follows. Every message names the dotted key as the user wrote it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from ctl_data.errors import ConfigError
from ctl_data.yamlio import load_yaml

Model = TypeVar("Model", bound=BaseModel)
Overrides = Sequence[str] | Mapping[str, Any]


class ConfigSection(BaseModel):
    """Base of every config section (pipeline, train and nav): unknown keys are errors, values
    are validated on assignment, and every number is finite (NaN and infinity are refused,
    inside lists too). Each numeric setting has a range; its description says why where the
    bound is not obvious."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """Parse ``dotted.key=value`` strings (values as YAML) into a flat dict."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        out[key] = load_yaml(raw, f"--set {key}: value {raw!r}") if raw.strip() else None
    return out


def _sub_model(model: type[BaseModel] | None, part: str, shown: str, key: str
               ) -> type[BaseModel] | None:
    """The model of field ``part`` (None below a plain dict or value, where nothing is known)."""
    if model is None:
        return None
    fields = model.model_fields
    if part not in fields:
        raise ConfigError(f"--set {key}: unknown key {shown!r} (known here: "
                          f"{', '.join(sorted(fields))})")
    ann = fields[part].annotation
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def apply_overrides(data: dict[str, Any], overrides: Overrides, model: type[BaseModel],
                    prefix: str = "") -> dict[str, Any]:
    """Set each override in ``data`` (the plain nested dict of a ``model``), in place.

    ``prefix`` (e.g. ``"train."``) is the part of every key that names the config itself: keys
    without it are refused, and messages show the keys with it."""
    flat = overrides if isinstance(overrides, Mapping) else parse_overrides(overrides)
    for key, value in flat.items():
        if not key.startswith(prefix):
            raise ConfigError(f"--set {key}: this command only takes {prefix}* keys")
        parts = key[len(prefix):].split(".")
        node = data
        cls: type[BaseModel] | None = model
        for i, part in enumerate(parts):
            shown = prefix + ".".join(parts[: i + 1])
            cls = _sub_model(cls, part, shown, key)
            if i == len(parts) - 1:
                node[part] = value
                break
            child = node.setdefault(part, {})
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"--set {key}: {shown!r} is not a section")
            node = child
    return data


def format_validation(err: ValidationError, source: str, prefix: str = "") -> str:
    """One line for a pydantic error: where, the dotted key, what is wrong, the value given."""
    first = err.errors()[0]
    dotted = ".".join(str(p) for p in first["loc"])
    loc = prefix + dotted if dotted else "(top level)"
    if first["type"] == "extra_forbidden":
        return f"{source}: unknown key {loc!r}"
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    got = repr(first.get("input"))
    if len(got) > 100:  # a whole section, when a rule across its keys fails
        got = got[:97] + "..."
    return f"{source}: key {loc!r}: {first['msg']} (got {got}){more}"


def validate(model: type[Model], data: Any, source: str, prefix: str = "") -> Model:
    """``model.model_validate(data)``, a validation error as a :class:`ConfigError`."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation(err, source, prefix)) from err
