"""The one YAML reader of ``ctl``: JSON data only, bounded before anything is built.

Pipelines, ``--envs`` files and ``--set`` values are YAML, and every one of them ends up as
JSON-like data (dicts, lists, strings, numbers, booleans, null). This loader keeps it so:

- **Types**: a YAML date or timestamp (``2024-01-01``), ``!!binary``, ``!!set``, ``!!omap``,
  ``!!pairs`` and every ``!!python/...`` tag are refused by name, with the line, instead of
  becoming a Python object no config can hold (quote a date to keep it as text).
- **Aliases**: an anchor (``&a``) may be reused (``*a``, ``<<: *a``), but the document it
  expands to may have at most :data:`MAX_NODES` nodes (a few hundred bytes of nested aliases
  can stand for billions: "billion laughs"), and an alias inside its own anchor (a recursive
  structure) is refused. Both are counted on the event stream, before any node is built.
- **Depth**: at most :data:`MAX_DEPTH` nested collections (deeper ones would overflow the
  recursion of the YAML composer and of every consumer after it).
- **Text**: the file must be UTF-8.

Every refusal is a :class:`~ctl_data.errors.ConfigError` naming the source (file, or ``--set
key``) and, where there is one, the line.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NoReturn

import yaml

from ctl_data.checked import read_bytes
from ctl_data.errors import ConfigError
from ctl_data.package_data import Traversable

#: Most nodes (scalars and collections, aliases expanded) one document may stand for. The
#: shipped pipelines have about 200.
MAX_NODES = 100_000
#: Most nested collections. The shipped pipelines nest 4 deep.
MAX_DEPTH = 64

_REFUSED_TAGS = {
    "tag:yaml.org,2002:timestamp": "a date/time",
    "tag:yaml.org,2002:binary": "!!binary data",
    "tag:yaml.org,2002:set": "a !!set",
    "tag:yaml.org,2002:omap": "an !!omap",
    "tag:yaml.org,2002:pairs": "!!pairs",
}


class JsonLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that builds only JSON types (see the module doc)."""


class RefusedValue(yaml.constructor.ConstructorError):
    """A well-formed YAML value that is not JSON data (a date, binary, a set, a Python tag)."""


def _refuse(what: str) -> Any:
    def construct(loader: JsonLoader, node: yaml.Node) -> NoReturn:
        shown = f" {_snippet(node.value)}" if isinstance(node, yaml.ScalarNode) else ""
        raise RefusedValue(None, None, f"{what}{shown} is not a JSON value; quote it to keep "
                           "it as text", node.start_mark)
    return construct


def _snippet(value: object) -> str:
    text = str(value)
    return repr(text if len(text) <= 40 else text[:37] + "...")


for _tag, _what in _REFUSED_TAGS.items():
    JsonLoader.add_constructor(_tag, _refuse(_what))


def _unknown_tag(loader: JsonLoader, node: yaml.Node) -> NoReturn:
    raise RefusedValue(
        None, None, f"tag {node.tag!r} is not allowed (only JSON types: mappings, lists, "
        "strings, numbers, booleans, null)", node.start_mark)


JsonLoader.add_constructor(None, _unknown_tag)


def _line(event: yaml.Event) -> str:
    mark = event.start_mark
    return f"line {mark.line + 1}: " if mark is not None else ""


def check_structure(text: str, source: str) -> None:
    """Refuse a document deeper than MAX_DEPTH, expanding to more than MAX_NODES nodes, or with
    a recursive alias; on the event stream, so nothing is built first."""
    total = 0
    stack: list[tuple[str | None, int]] = []  # open collections: (anchor, total at start)
    sizes: dict[str, int] = {}  # closed anchors -> nodes they stand for
    for ev in yaml.parse(text, Loader=JsonLoader):
        if isinstance(ev, yaml.AliasEvent):
            if ev.anchor not in sizes:
                if any(a == ev.anchor for a, _ in stack):
                    raise ConfigError(f"{source}: {_line(ev)}alias *{ev.anchor} is inside its "
                                      f"own anchor &{ev.anchor} (a recursive structure)")
                continue  # undefined: the composer names it
            total += sizes[ev.anchor]
        elif isinstance(ev, yaml.ScalarEvent):
            total += 1
            if ev.anchor:
                sizes[ev.anchor] = 1
        elif isinstance(ev, yaml.CollectionStartEvent):
            if len(stack) >= MAX_DEPTH:
                raise ConfigError(f"{source}: {_line(ev)}nested deeper than {MAX_DEPTH} levels")
            stack.append((ev.anchor, total))
            if ev.anchor:  # redefined: aliases inside now refer to this open collection
                sizes.pop(ev.anchor, None)
            total += 1
        elif isinstance(ev, yaml.CollectionEndEvent):
            anchor, start = stack.pop()
            if anchor:
                sizes[anchor] = total - start
        if total > MAX_NODES:
            raise ConfigError(f"{source}: {_line(ev)}expands to more than {MAX_NODES} nodes "
                              "(aliases of aliases?); write the values out")


def load_yaml(text: str, source: str) -> Any:
    """Parse one YAML document of JSON data; ConfigError naming ``source`` for anything else."""
    try:
        check_structure(text, source)
        return yaml.load(text, Loader=JsonLoader)  # JsonLoader is a SafeLoader
    except RefusedValue as err:
        raise ConfigError(f"{source}: {_one_line(err)}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{source}: not valid YAML: {_one_line(err)}") from err


def read_text(path: str | Path | Traversable, source: str | None = None) -> str:
    """A UTF-8 text file (a path, or a shipped file of :mod:`ctl_data.package_data`);
    ConfigError naming ``source`` (default: the path) if it is not."""
    p = Path(path) if isinstance(path, str) else path
    where = source or str(p)
    try:
        # a path: the checked reader's (a regular file, size-limited); a shipped file: its bytes
        raw = (read_bytes(p, "the file", ConfigError, limit=-1)
               if isinstance(p, Path) and os.path.lexists(p) else p.read_bytes())
    except OSError as err:
        raise ConfigError(f"{where}: cannot read: {err.strerror or err}") from err
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise ConfigError(f"{where}: line {line}: not UTF-8 text (byte 0x{raw[err.start]:02x} "
                          f"at offset {err.start}); save the file as UTF-8") from err


def read_yaml(path: str | Path | Traversable, source: str | None = None) -> Any:
    """Read a UTF-8 YAML file with :func:`load_yaml`; ``source`` defaults to the path."""
    where = source or str(path)
    return load_yaml(read_text(path, where), where)


def _one_line(err: yaml.YAMLError) -> str:
    """A YAML error as one line: the problem and where (PyYAML spreads it over several)."""
    if isinstance(err, yaml.MarkedYAMLError):
        mark = err.problem_mark or err.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        what = err.problem or err.context or type(err).__name__
        return f"{where}{what}"
    return " ".join(str(err).split())


def one_line(text: object) -> str:
    """``text`` safe for one line of a YAML comment or a report: every character that is not
    printable (a newline, a carriage return, a tab, U+2028, other control characters) written
    as its escape (``\\n``, ``\\x85``, ``\\u2028``), so a name cannot end the comment and add
    keys, whatever its characters; printable ones (``é``, ``#``) are kept."""
    out = []
    for c in str(text):
        if c.isprintable():
            out.append(c)
        elif c in "\n\r\t":
            out.append({"\n": "\\n", "\r": "\\r", "\t": "\\t"}[c])
        else:
            out.append(f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}")
    return "".join(out)
