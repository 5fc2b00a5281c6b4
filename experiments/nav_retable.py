"""Recompute Table IV's statistics of a finished ``ctl-train navigate`` run from its nav.json
with the current code (``ctl_data.nav.table``): the rows, proposed's paired comparisons and
the ranking, from the per-trial outcomes it stored; then write nav.json and nav.md again. No
trial is rerun: the trials are what they were, only what is computed from them changes.

    .venv/bin/python -m experiments.nav_retable NAV_DIR/nav.json --out RESULT_STEM
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ctl_data.atomic import atomic_write_json, atomic_write_text
from ctl_data.nav import table
from ctl_data.nav.report import render_markdown
from ctl_data.nav.results import read_nav


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("nav", type=Path, help="a nav.json written by ctl-train navigate")
    ap.add_argument("--out", type=Path, required=True,
                    help="writes OUT.json and OUT.md (the same kinds of file)")
    a = ap.parse_args(argv)
    doc = read_nav(a.nav)
    rows = table.group_rows(doc.methods, doc.seed)
    comps = table.comparisons(doc.methods, seed=doc.seed)
    doc = doc.model_copy(update={"table": rows, "comparisons": comps,
                                 "ranking": table.ranking(rows, comps)})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out.with_suffix(".md"), render_markdown(doc))
    atomic_write_json(a.out.with_suffix(".json"), doc.model_dump(mode="json"), sort_keys=False)
    print(f"{a.out.with_suffix('.json')}: {len(doc.methods)} models, {len(comps)} comparisons")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
