"""What goes into a dataset: environments given as ``NAME=PATHS`` or a YAML file, resolved to
bags and extracted folders, then to one extracted folder per bag (extracting what is missing).

An environment's paths are bags (``.mcap``, ``.bag``, rosbag2 folders) or folders written by
``ctl-data extract`` (they hold a ``manifest.json``), literal or as globs, comma-separated in one
argument: ``d1=bags/park_*.mcap`` or ``d1=bags/a.mcap,bags/b.mcap``. The YAML form maps names to
a path or a list of paths, in order::

    d1: bags/park_*.mcap
    d2: [bags/river_01.mcap, extracted/river_02]
"""

from __future__ import annotations

import glob
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError, DatasetError
from ctl_data.yamlio import JsonLoader, load_yaml, read_text

if TYPE_CHECKING:
    from ctl_data.executor import ExecutorSpec

ENV_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
BAG_SUFFIXES = {".mcap", ".bag", ".db3"}
GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class Source:
    """One input of an environment: a bag to extract, or an extracted folder."""

    path: Path
    kind: str  # "bag" | "extracted"


def _check_name(name: str, where: str) -> str:
    if not ENV_NAME.fullmatch(name):  # fullmatch: `$` would let a trailing newline in
        raise ConfigError(f"{where}: environment name {name!r} must be letters, digits, '_', '-' "
                          "or '.' (it becomes the folder env=NAME), e.g. d1=bags/park_*.mcap")
    return name


def parse_env_args(args: Sequence[str]) -> dict[str, list[str]]:
    """``["d1=a/*.mcap", "d2=b.mcap,c.mcap"]`` -> ``{"d1": [...], "d2": [...]}`` in order.

    Raises:
        ConfigError: an argument is not ``NAME=PATHS``, a name is not valid, or is given twice.
    """
    envs: dict[str, list[str]] = {}
    for arg in args:
        name, sep, value = arg.partition("=")
        name = name.strip()
        if not sep or not name or not value.strip():
            raise ConfigError(f"environment argument {arg!r}: expected NAME=PATHS, e.g. "
                              "d1=bags/park_*.mcap (several paths comma-separated)")
        _check_name(name, f"environment argument {arg!r}")
        if name in envs:
            raise ConfigError(f"environment {name!r} is given twice; give each environment once "
                              f"(several paths: {name}=a.mcap,b.mcap)")
        envs[name] = [p.strip() for p in value.split(",") if p.strip()]
    return envs


def load_envs_yaml(path: str | Path) -> dict[str, list[str]]:
    """Environments from a YAML mapping ``name: path | [paths]``; relative to the file.

    Raises:
        ConfigError: the file cannot be read or is not such a mapping, a name is not valid or
            is given twice, or a value is not a path or a list of paths.
    """
    p = Path(path)
    where = f"--envs {p}"
    text = read_text(p, where)
    data: Any = load_yaml(text, where)  # bounded and JSON-only (ctl_data.yamlio)
    # duplicate keys: PyYAML keeps the last; detect them to refuse like the CLI does
    node = yaml.compose(text, Loader=JsonLoader)
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"--envs {p}: expected a mapping of environment name -> paths")
    keys = [str(k.value) for k, _ in node.value] if node is not None else []
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise ConfigError(f"--envs {p}: environment {dupes[0]!r} is given twice")
    envs: dict[str, list[str]] = {}
    for name, value in data.items():
        _check_name(str(name), f"--envs {p}")
        items = value if isinstance(value, list) else [value]
        if not items or not all(isinstance(i, str) and i.strip() for i in items):
            raise ConfigError(f"--envs {p}: environment {name!r}: expected a path or a list of "
                              f"paths, got {value!r}")
        envs[str(name)] = [i if Path(i).is_absolute() else str(p.parent / i) for i in items]
    return envs


def merge_envs(*groups: dict[str, list[str]]) -> dict[str, list[str]]:
    """Join environments from several sources.

    Raises:
        ConfigError: a name is given twice.
    """
    out: dict[str, list[str]] = {}
    for g in groups:
        for name, paths in g.items():
            if name in out:
                raise ConfigError(f"environment {name!r} is given twice (arguments and --envs)")
            out[name] = list(paths)
    return out


def _classify(p: Path, env: str) -> Source:
    if p.is_dir() and (p / "manifest.json").exists():
        return Source(p, "extracted")
    rosbag2 = p.is_dir() and (p / "metadata.yaml").exists()
    if (p.is_file() and p.suffix in BAG_SUFFIXES) or rosbag2:
        return Source(p, "bag")
    raise ConfigError(f"environment {env}: {p} is neither a bag (.mcap, .bag, rosbag2 folder) nor "
                      "an extracted folder (with manifest.json)")


def resolve_sources(envs: Mapping[str, Sequence[str | Path]]) -> dict[str, list[Source]]:
    """Expand globs; every pattern must match; a bag may belong to one environment only."""
    if not envs:
        raise ConfigError("no environment given: pass NAME=PATHS (e.g. d1=bags/park_*.mcap) or "
                          "--envs envs.yaml")
    out: dict[str, list[Source]] = {}
    owner: dict[Path, str] = {}
    for env, patterns in envs.items():
        _check_name(env, "environment")
        if not patterns:
            raise ConfigError(f"environment {env}: no path given")
        sources: list[Source] = []
        for pattern in patterns:
            text = str(pattern)
            if GLOB_CHARS & set(text):
                matches = sorted(glob.glob(text, recursive=True))
                if not matches:
                    raise ConfigError(f"environment {env}: {text!r} matches nothing")
            else:
                if not Path(text).exists():
                    raise ConfigError(f"environment {env}: {text} does not exist")
                matches = [text]
            for m in matches:
                src = _classify(Path(m), env)
                key = src.path.resolve()
                if key in owner:
                    raise ConfigError(f"{src.path} is given twice (environment {owner[key]} and "
                                      f"{env}); a bag belongs to one environment")
                owner[key] = env
                sources.append(src)
        out[env] = sources
    return out


def extracted_folders(
    sources: dict[str, list[Source]],
    cfg: PipelineConfig,
    work: Path,
    workers: int = 1,
    progress: bool = False,
    executor: ExecutorSpec | None = None,
) -> dict[str, list[Path]]:
    """One extracted folder per input; bags are extracted (cached) into ``work/<bag id>/``
    (one job per bag on ``executor``, default the local pool of ``workers``)."""
    from ctl_data.extract import extract_many
    from ctl_data.extract.run import check_bag_id

    bags = [s.path for srcs in sources.values() for s in srcs if s.kind == "bag"]
    ids = [check_bag_id(b) for b in bags]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        same = [str(b) for b, i in zip(bags, ids, strict=True) if i == dupes[0]]
        raise ConfigError(f"bags {', '.join(same)} share the id {dupes[0]!r}: their extracted "
                          "folders would collide (rename one)")
    dest: dict[Path, Path] = {}
    if bags:
        # extract_many writes into out for one bag, out/<id>/ for several: keep <id>/ always
        target = work / ids[0] if len(bags) == 1 else work
        # the work folder is build-dataset's cache: another bag's extraction there is replaced
        results = extract_many(bags, cfg, target, stages=None, workers=workers,
                               progress=progress, overwrite=True, executor=executor)
        for b, r in zip(bags, results, strict=True):
            dest[b] = Path(r.out_dir)
    out: dict[str, list[Path]] = {}
    for env, srcs in sources.items():
        out[env] = [dest[s.path] if s.kind == "bag" else s.path for s in srcs]
    return out


def check_unique_bags(folders: dict[str, list[Path]], bag_ids: dict[Path, str]) -> None:
    """Two inputs that are the same bag (e.g. a bag and its extracted folder) are refused."""
    seen: dict[str, tuple[str, Path]] = {}
    for env, fs in folders.items():
        for f in fs:
            i = bag_ids[f]
            if i in seen:
                raise DatasetError(f"bag id {i!r} appears twice: {seen[i][1]} (environment "
                                   f"{seen[i][0]}) and {f} (environment {env})")
            seen[i] = (env, f)
