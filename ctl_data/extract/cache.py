"""Cache keys, provenance hashes and the manifest of an extraction folder.

A product's ``pipeline_hash`` is the hash of exactly the view of config sections its stage was
handed (:meth:`ctl_data.extract.products.Product.view`), with the files it reads besides the
config (the encoder), chained through the ``pipeline_hash`` of what it depends on. It is
stamped into the product's table (metadata, and per row for contacts) and recorded for the
product in the manifest. The cache key adds the bag fingerprint and the software version, so
the key and the provenance cannot disagree with what the stage read.

Each product's entry also records the sha256 of its file as written (``sha256``); a rerun
reuses a product only if its file still has those bytes (:func:`is_cached`), and recomputes it
(and what depends on it) otherwise.

The manifest carries a ``format_version`` (:data:`ctl_data.versions.FORMATS`, ``"manifest"``).
One without it, or of another major version, is read as no manifest: its products are
recomputed and it is overwritten, as a damaged one is; a newer minor version is read, with a
warning.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from ctl_data import __version__
from ctl_data.atomic import atomic_write_json, file_sha256
from ctl_data.bags import Bag
from ctl_data.config import digest
from ctl_data.errors import DatasetError
from ctl_data.extract.products import BY_NAME
from ctl_data.extract.views import HASH_EXCLUDE
from ctl_data.versions import FORMATS, check_format

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MANIFEST_VERSION = FORMATS["manifest"].current  # written as the manifest's "format_version"


def bag_fingerprint(bag: Bag) -> str:
    """Cheap content fingerprint: time span, and per-topic type and count."""
    topics = {t: (i.msgtype, i.count) for t, i in bag.topics.items()}
    return digest([bag.start_ns, bag.end_ns, topics], default=str)


def _dump(value: Any, exclude: tuple[str, ...]) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", exclude=set(exclude) or None)
    if isinstance(value, dict):
        return {k: _dump(v, ()) for k, v in value.items()}
    return value


def sections_hash(view: Any) -> str:
    """Hash of a product's view: every section it was handed, less the hash-excluded knobs,
    and the content of the files it reads besides the config (the encoder)."""
    d = {f.name: _dump(getattr(view, f.name), tuple(f.metadata.get(HASH_EXCLUDE, ())))
         for f in dataclasses.fields(view)}
    files = view.input_files() if hasattr(view, "input_files") else {}
    return digest({"sections": d, **files} if files else d)


def product_hashes(views: dict[str, Any]) -> dict[str, str]:
    """``pipeline_hash`` per planned product (dependencies first: the table is in that order)."""
    out: dict[str, str] = {}
    for name, view in views.items():
        own = sections_hash(view)
        deps = BY_NAME[name].depends_on
        out[name] = digest([own, {d: out[d] for d in deps}], default=str) if deps else own
    return out


def product_keys(hashes: dict[str, str], fingerprint: str) -> dict[str, str]:
    """Cache key per product: its provenance hash on this bag with this software."""
    return {name: digest([fingerprint, h, __version__], default=str)
            for name, h in hashes.items()}


def load_manifest(out_dir: Path) -> dict[str, Any]:
    """The folder's manifest, or ``{}`` (nothing cached) where there is none, it is damaged or
    of another major format version."""
    path = out_dir / MANIFEST
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}  # a damaged manifest only costs a recomputation
    if not isinstance(data, dict):
        return {}
    found = data.get("format_version", "0.0")  # written without one before version 1.0
    try:
        check_format("manifest", found, str(path))
    except DatasetError:
        log.info("%s: extraction manifest format v%s, this ctl writes v%s: recomputing its "
                 "products", path, found, MANIFEST_VERSION)
        return {}
    return data


def is_cached(manifest: dict[str, Any], name: str, key: str, pipeline_hash: str,
              out_dir: Path) -> bool:
    """The manifest has ``name`` with this key and provenance hash, and its file is there with
    the content hash recorded when it was written. A file whose bytes differ from that hash
    (changed, damaged, written by another run, or an entry without its hash) is not cached: the
    product is recomputed, with a warning."""
    entry = manifest.get("products", {}).get(name)
    if not (isinstance(entry, dict) and entry.get("key") == key
            and entry.get("pipeline_hash") == pipeline_hash):
        return False
    path = out_dir / BY_NAME[name].file
    if not path.is_file():
        return False
    if file_sha256(path) != entry.get("sha256"):
        log.warning("%s: its content does not match the sha256 recorded in %s (changed or "
                    "damaged since it was written): recomputing it", path, out_dir / MANIFEST)
        return False
    return True


def write_manifest(out: Path, base: dict[str, Any], timing: dict[str, float],
                   worker: dict[str, Any] | None = None) -> None:
    """Write the manifest; ``timing_s`` holds seconds per step and, under ``worker``, which
    engine, node, host and process ran the extraction (:func:`ctl_data.executor.where`)."""
    timing_s: dict[str, Any] = {k: round(v, 4) for k, v in timing.items()}
    if worker is not None:
        timing_s["worker"] = worker
    atomic_write_json(out / MANIFEST, {**base, "timing_s": timing_s})
