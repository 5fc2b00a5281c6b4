"""What a full-size claim check cost, per world, from the results it wrote: wall time, CPU time
of its training workers, and the load average at its start and end (issue 31's "the full claim
check in <= 2 hours"), with the data each world needed (simulate, encoder, extract, build) where
a timing file of ``experiments/claim_data.py`` runs is given.

    .venv/bin/python -m bench.claim_full_cost experiments/results/claim_check-full-rel.json \\
        [--data-times claim/data12.times] [--out bench/results/claim_full.json]

A world that a run resumed (its stages already trained) shows the resume's cost, not the
training's: give the results file of the run that trained it (several are accepted; the first
that lists a world wins).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results" / "claim_full.json"


def world_costs(results: list[dict[str, Any]], inputs: str = "paper") -> dict[str, Any]:
    """Per world: wall s, CPU s (workers and self), load at start and end, the file it came
    from; and the sums."""
    worlds: dict[str, Any] = {}
    for res in results:
        for name, entry in res["worlds"].items():
            r = entry["inputs"].get(inputs)
            if r is None or name in worlds:
                continue
            worlds[name] = {"wall_s": r["wall_s"],
                            "cpu_s": round(r["cpu_s_children"] + r["cpu_s_self"], 1),
                            "loadavg_start": r["loadavg_start"], "loadavg_end": r["loadavg_end"],
                            "methods": sorted(r["table_ii"]), "seeds": res["seeds"],
                            "budget": res["budget"], "from": res.get("_file")}
    walls = [w["wall_s"] for w in worlds.values()]
    cpus = [w["cpu_s"] for w in worlds.values()]
    return {"worlds": worlds, "total_wall_s": round(sum(walls), 1),
            "total_cpu_s": round(sum(cpus), 1), "total_wall_h": round(sum(walls) / 3600, 2)}


def data_costs(path: Path) -> dict[str, Any]:
    """``world W rc R S s load ...`` lines of a claim_data timing file -> seconds per world."""
    out: dict[str, Any] = {}
    for line in path.read_text().splitlines():
        m = re.match(r"world (\S+) rc (\d+) (\d+) s load (.*)", line)
        if m:
            out[f"w{m.group(1)}"] = {"rc": int(m.group(2)), "wall_s": int(m.group(3)),
                                     "loadavg_end": [float(x) for x in m.group(4).split()]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, nargs="+", help="claim_check results JSON files.")
    ap.add_argument("--inputs", default="paper")
    ap.add_argument("--data-times", type=Path, help="A timing file of claim_data runs.")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    loaded = []
    for f in args.results:
        res = json.loads(f.read_text())
        res["_file"] = f.name
        loaded.append(res)
    out = world_costs(loaded, args.inputs)
    if args.data_times is not None:
        out["data"] = data_costs(args.data_times)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
