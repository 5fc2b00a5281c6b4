"""Backbone arithmetic: deviation of bf16 (and int8) from fp32, and frames/s against the peak.

    python -m bench.bench_precision                 # deviation + speed (interleaved rounds)
    python -m bench.bench_precision --only deviation
    python -m bench.bench_precision --compile       # also try torch.compile (slow to build)
    python -m bench.bench_precision --only batching --frames 8 --encoder ENC  # batch 1 vs 4

Deviation: ``Backbone.patch_tokens`` of random-vit (ViT-S/14, 4 registers, 224x308) on
``--frames`` images of the simulator (the ``mixed`` 30 s bag of bench_visual if it is there, else
blocky random texture), fp32 against each other variant: per-token cosine similarity (mean and
minimum), relative L2 error of the tokens, and the error of the latents a ``pca`` and an ``ae``
encoder (fitted on the fp32 tokens, as ``ctl-train encoder`` does) give, in units of the fp32
latents' standard deviation. Two backbones: the default random-vit (LayerScale 1e-5: each token
mostly its own patch) and LayerScale 1.0 (the stress case: twelve blocks really mix, so rounding
errors travel through every attention and MLP).

Variants: ``fp32``; ``bf16`` (what ``visual.precision: bf16`` does: ``torch.autocast`` on the CPU,
matrix products in bfloat16, norms and softmax in fp32); ``bf16_weights`` (the whole model and
input cast to bfloat16, norms included); ``int8_dynamic`` (``torch.ao`` dynamic quantisation of
every Linear: int8 weights, activations quantised per batch; the patch convolution stays fp32).

Speed: frames/s per variant at batch 1, 4 and 8 (``visual.num_threads`` threads), rounds
interleaved so that load from other jobs falls on every variant alike, best round kept; achieved
GFLOP/s = frames/s x the model's FLOPs per frame (counted from the architecture: every matrix
product of the 12 blocks, the attention's two products and the patch embedding, 2 FLOP per
multiply-add), against this machine's peak: cores x clock x FLOP per cycle, 64 for fp32 AVX-512
(two 16-lane FMA ports) and 2048 for AMX bf16 (one 16x32 by 32x16 tile product, 16 cycles per
16x16x32 multiply-adds = 1024 multiply-adds per cycle). The clock is /proc/cpuinfo's ``cpu MHz``.

Writes ``bench/results/precision.json`` (with the load average before and after each part).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench import bench_scaling as scaling
from bench import bench_visual as bv
from ctl_data.bags import decode as dec
from ctl_data.bags import open_bag
from ctl_data.config import VisualConfig
from ctl_data.pipeline_file import load_pipeline
from ctl_data.visual import backbone as bb
from ctl_data.visual.encoder import fit_encoder
from ctl_data.visual.features import FeatureExtractor
from tools import compare_outputs as co

ROOT = Path(__file__).resolve().parent.parent

RESULTS = ROOT / "bench" / "results"
DATA = ROOT / "bench" / "_data"
VARIANTS = ("fp32", "bf16", "bf16_weights", "int8_dynamic")


def flops_per_frame(arch: bb.VitArch, image_size: tuple[int, int]) -> float:
    """Multiply-adds x 2 of one image: patch embedding, then per block qkv, attention, proj, MLP."""
    hp, wp = image_size[0] // arch.patch, image_size[1] // arch.patch
    n = hp * wp + 1 + arch.registers
    d = arch.hidden
    patch = hp * wp * (3 * arch.patch ** 2) * d
    block = n * (3 * d * d + d * d + 2 * 4 * d * d) + 2 * n * n * d
    return 2.0 * (patch + arch.layers * block)


def peak_gflops(threads: int) -> dict[str, Any]:
    mhz = 0.0
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                mhz = float(line.split(":")[1])
                break
    except OSError:
        pass
    ghz = mhz / 1000
    return {"cores": threads, "clock_ghz": ghz, "fp32_avx512_flop_per_cycle": 64,
            "bf16_amx_flop_per_cycle": 2048,
            "fp32_peak_gflops": round(threads * ghz * 64, 1),
            "bf16_amx_peak_gflops": round(threads * ghz * 2048, 1),
            "bf16_flags": bb.cpu_bf16_flags()}


def images(n: int) -> tuple[list[np.ndarray], str]:
    bag = DATA / "visual_mixed_30s_seed0.mcap"
    if bag.exists():
        topic = load_pipeline("sim", []).topics.image
        out = []
        with open_bag(bag) as b:
            for i, (_, msgtype, _, msg) in enumerate(b.messages([topic])):
                if i % 7 == 0:
                    out.append(dec.image_rgb(msg, msgtype))
                if len(out) == n:
                    break
        if len(out) == n:
            return out, f"{bag.name}, every 7th image"
    rng = np.random.default_rng(0)
    import cv2

    out = []
    for _ in range(n):
        small = rng.integers(0, 256, (45, 80, 3), dtype=np.uint8)
        out.append(cv2.resize(small, (640, 360), interpolation=cv2.INTER_LINEAR))
    return out, "blocky random texture 640x360"


class Variant:
    """A backbone run one way; ``tokens(images)`` -> (B, Hp, Wp, D) float32."""

    def __init__(self, name: str, layerscale: float, batch: int, threads: int,
                 compiled: bool = False) -> None:
        self.name = name
        cfg = VisualConfig(backbone="random-vit", batch_size=batch, num_threads=threads,
                           precision="bf16" if name == "bf16" else "fp32")
        arch = bb.ARCHITECTURES["random-vit"]
        model = bb.build_model(arch, seed=cfg.seed, layerscale=layerscale)
        if name == "bf16_weights":
            model = model.to(torch.bfloat16)
        elif name == "int8_dynamic":
            from torch.ao.quantization import quantize_dynamic

            model = quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
        if compiled:
            model = torch.compile(model)  # type: ignore[assignment]
        self.b = bb.Backbone(model, arch, cfg, {})
        if name == "bf16_weights":
            pre = self.b.preprocess
            self.b.preprocess = lambda ims: pre(ims).to(torch.bfloat16)  # type: ignore[method-assign]

    def tokens(self, ims: list[np.ndarray]) -> np.ndarray:
        return self.b.patch_tokens(ims)


def _cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.reshape(-1, a.shape[-1]).astype(np.float64), b.reshape(-1, b.shape[-1])
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-30)


def deviation(ims: list[np.ndarray], threads: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for ls_name, ls in (("layerscale_1e-5_default", bb.RANDOM_LAYERSCALE),
                        ("layerscale_1.0_stress", 1.0)):
        ref = Variant("fp32", ls, 4, threads).tokens(ims)
        flat = ref.reshape(-1, ref.shape[-1])
        encs = {m: fit_encoder(flat, 3, m, seed=0, epochs=15)[0] for m in ("pca", "ae")}
        lat_ref = {m: e.encode(flat) for m, e in encs.items()}
        entry: dict[str, Any] = {}
        for name in VARIANTS[1:]:
            tok = Variant(name, ls, 4, threads).tokens(ims)
            cos = _cos(ref, tok)
            rel = float(np.linalg.norm(tok - ref) / np.linalg.norm(ref))
            lat = {}
            for m, e in encs.items():
                lt = e.encode(tok.reshape(-1, tok.shape[-1]))
                sd = lat_ref[m].std(axis=0)
                err = np.abs(lt - lat_ref[m]) / sd
                lat[m] = {"mean_abs_err_per_std": round(float(err.mean()), 5),
                          "max_abs_err_per_std": round(float(err.max()), 4)}
            entry[name] = {"token_cosine_mean": round(float(cos.mean()), 6),
                           "token_cosine_min": round(float(cos.min()), 6),
                           "token_rel_l2_error": round(rel, 5), "latent": lat}
            print(f"deviation: {ls_name}: {name}: cosine mean {cos.mean():.6f} min "
                  f"{cos.min():.6f}, rel L2 {rel:.4f}, latent pca {lat['pca']} ae {lat['ae']}",
                  flush=True)
        out[ls_name] = entry
    # fp32 against fp32 at another batch size: is the fp32 arithmetic batch-independent?
    a = Variant("fp32", bb.RANDOM_LAYERSCALE, 1, threads).tokens(ims[:8])
    b = Variant("fp32", bb.RANDOM_LAYERSCALE, 8, threads).tokens(ims[:8])
    out["fp32_batch1_vs_batch8_identical"] = bool(np.array_equal(a, b))
    out["fp32_batch1_vs_batch8_max_abs"] = float(np.abs(a - b).max())
    return out


def speed(ims: list[np.ndarray], threads: int, rounds: int, names: list[str],
          compiled: bool, batches: tuple[int, ...] = (1, 4, 8)) -> dict[str, Any]:
    arch = bb.ARCHITECTURES["random-vit"]
    fl = flops_per_frame(arch, (224, 308))
    peak = peak_gflops(threads)
    res: dict[str, Any] = {"gflop_per_frame": round(fl / 1e9, 3), "peak": peak,
                           "threads": threads, "rounds": rounds, "frames": len(ims),
                           "compiled": compiled, "load_avg_before": list(os.getloadavg())}
    for batch in batches:
        vs = {n: Variant(n, bb.RANDOM_LAYERSCALE, batch, threads, compiled) for n in names}
        for v in vs.values():
            v.tokens(ims[:batch])  # warm-up (and the compile, where asked)
        best = dict.fromkeys(vs, float("inf"))
        for _ in range(rounds):
            for n, v in vs.items():
                t0 = time.perf_counter()
                v.tokens(ims)
                best[n] = min(best[n], time.perf_counter() - t0)
        for n in vs:
            fps = len(ims) / best[n]
            pk = peak["fp32_peak_gflops"] if n in ("fp32",) else peak["bf16_amx_peak_gflops"]
            res[f"{n}_batch{batch}"] = {"frames_per_s": round(fps, 2),
                                        "gflops": round(fps * fl / 1e9, 1),
                                        "of_peak": round(fps * fl / 1e9 / pk, 4) if pk else None}
            print(f"speed: batch {batch}: {n}: {fps:.2f} frames/s, {fps * fl / 1e9:.0f} GFLOP/s",
                  flush=True)
        res[f"bf16_over_fp32_batch{batch}"] = round(best["fp32"] / best["bf16"], 3) \
            if "bf16" in best and "fp32" in best else None
    res["load_avg_after"] = list(os.getloadavg())
    return res


def probe(seconds: float, methods: list[str], splits: int, extra: list[str]) -> dict[str, Any]:
    """bench_visual's terrain-class probe, the whole pipeline (encoder + extract) per precision;
    ``extra``: more pipeline overrides for both (e.g. visual.num_threads=1)."""
    bv.DATA = DATA
    out: dict[str, Any] = {"bag_seconds": seconds, "splits": splits, "overrides": extra,
                           "load_avg_before": list(os.getloadavg())}
    mixed = bv.sim_bag("mixed", seconds, 0)
    bags = {env: bv.sim_bag(env, seconds, 0) for env in bv.ENVS}
    for prec in ("fp32", "bf16"):
        sets = [f"visual.precision={prec}", *extra]
        for method in methods:
            t0 = time.perf_counter()
            enc, _ = bv.bench_encoder(mixed, method, sets)
            r = bv.bench_probe(bags, enc, sets, 2.0, list(range(splits)))
            out.setdefault(prec, {})[method] = {
                "pooled_accuracy": r["pooled"]["accuracy"],
                "mean_per_env_accuracy": r["mean_per_env_accuracy"],
                "per_env": {e: v["accuracy"] for e, v in r["per_env"].items()},
                "wall_s": round(time.perf_counter() - t0, 1)}
    for method in methods:
        a, b = out["fp32"][method], out["bf16"][method]
        out[f"bf16_minus_fp32_points_{method}"] = {
            "pooled": round(100 * (b["pooled_accuracy"] - a["pooled_accuracy"]), 2),
            "mean_per_env": round(100 * (b["mean_per_env_accuracy"] -
                                         a["mean_per_env_accuracy"]), 2),
            "max_abs_per_env": round(max(abs(100 * (b["per_env"][e] - a["per_env"][e]))
                                         for e in a["per_env"]), 2)}
    out["load_avg_after"] = list(os.getloadavg())
    return out


def batching(ims: list[np.ndarray], encoder: Path, threads: int) -> dict[str, Any]:
    """Latent grids (backbone + ``encoder``) of each image alone, as the mapper's backbone saw
    them when every 2 Hz snapshot flushed its buffer, against batches of 4, as it sees them now
    (``visual.batch_size`` across snapshots): bit-identical or not, per precision."""
    out: dict[str, Any] = {"encoder": str(encoder), "frames": len(ims), "threads": threads,
                           "load_avg_before": list(os.getloadavg())}
    for prec in ("fp32", "bf16"):
        grids = []
        for bs in (1, 4):
            fx = FeatureExtractor.from_config(VisualConfig(
                backbone="random-vit", precision=prec, batch_size=bs, num_threads=threads,
                encoder=str(encoder)))
            grids.append(np.concatenate([fx.latent_grids(ims[i:i + bs])
                                         for i in range(0, len(ims), bs)]))
        a, b = grids
        out[prec] = {"batch1_vs_batch4_bit_identical": bool(a.tobytes() == b.tobytes()),
                     "max_abs_diff": float(np.max(np.abs(a - b))),
                     "latent_std": round(float(a.std()), 4)}
        print(f"batching: {prec}: {out[prec]}", flush=True)
    out["load_avg_after"] = list(os.getloadavg())
    return out


def extract_speed(bag: Path, encoder: Path, before: Path | None, repeat: int = 1,
                  no_overlap: bool = True, precisions: tuple[str, ...] = ("fp32", "bf16")
                  ) -> dict[str, Any]:
    """``ctl-data extract`` (every stage but contacts, the visual stage at 2 Hz) of one bag per
    precision, child processes side by side; with ``before`` (another checkout, one that has
    ``visual.precision``) the same runs of that code too, and their outputs compared with this
    code's. ``repeat``: that many rounds over every run in turn; per run the median wall and
    CPU time, every round's wall time (``wall_s_rounds``), the other fields the last round's.
    Real-time factor bounds on 2 idle cores from CPU time: bag_s / cpu_s if nothing ran in
    parallel, 2 x that if everything used both cores."""
    with open_bag(bag) as b:
        bag_s = (b.end_ns - b.start_ns) / 1e9
    stages = "traction,elevation,visual,snapshots"
    out: dict[str, Any] = {"bag": bag.name, "bag_s": round(bag_s, 2), "stages": stages,
                           "visual_rate_hz": 2.0, "rounds": repeat, "runs": {}}
    # each precision with the backbone on its worker thread (visual.overlap, the default) and
    # without (the pass waits for each batch), side by side
    runs: list[tuple[str, Path, str, bool]] = [
        (f"{p}{'' if ov else '_no_overlap'}", ROOT, p, ov)
        for p in precisions for ov in ((True, False) if no_overlap else (True,))]
    if before is not None:
        runs = [(f"before_{p}", before, p, True) for p in precisions] + runs
    rounds: dict[str, list[dict[str, Any]]] = {name: [] for name, *_ in runs}
    for _ in range(repeat):
        for name, root, prec, overlap in runs:
            dest = DATA / "extract_speed" / name
            shutil.rmtree(dest, ignore_errors=True)
            sets = ["--set", f"visual.encoder={encoder}", "--set", f"visual.precision={prec}"]
            if root == ROOT:
                sets += ["--set", f"visual.overlap={str(overlap).lower()}"]
            cmd = [sys.executable, "-m", "ctl_data.cli", "extract", str(bag), "--out", str(dest),
                   "--stages", stages, "--quiet", *sets]
            m = scaling.measure(cmd, env={"PYTHONPATH": str(root)}, cwd=root)
            timing = json.loads((dest / "manifest.json").read_text())["timing_s"]
            m.update({"timing_s": {k: round(v, 2) for k, v in timing.items()
                                   if isinstance(v, (int, float))},
                      "rtf_wall": round(bag_s / m["wall_s"], 2),
                      "rtf_2_idle_cores_bounds_from_cpu": [round(bag_s / m["cpu_s"], 2),
                                                           round(2 * bag_s / m["cpu_s"], 2)],
                      "code": str(root), "out": str(dest)})
            rounds[name].append(m)
            print(f"extract {name}: wall {m['wall_s']} s ({m['rtf_wall']}x), cpu {m['cpu_s']} "
                  f"s, timing {timing}", flush=True)
    for name, ms in rounds.items():
        walls = [m["wall_s"] for m in ms]
        out["runs"][name] = {**ms[-1], "wall_s": round(statistics.median(walls), 2),
                             "cpu_s": round(statistics.median(m["cpu_s"] for m in ms), 2),
                             "rtf_wall": round(bag_s / statistics.median(walls), 2),
                             "wall_s_rounds": walls}
    r = out["runs"]
    if "fp32" in r and "bf16" in r:
        out["bf16_over_fp32_cpu"] = round(r["fp32"]["cpu_s"] / r["bf16"]["cpu_s"], 3)
        out["bf16_over_fp32_wall"] = round(r["fp32"]["wall_s"] / r["bf16"]["wall_s"], 3)

    def differences(a: str, b: str, ignore: set[str]) -> list[str]:
        # the manifest's top-level pipeline_hash is the whole run config's (resource knobs
        # included, like visual.num_threads), the products' hashes are not
        return [d for d in co.compare_trees(Path(r[a]["out"]), Path(r[b]["out"]), ignore)
                if not d.startswith("manifest.json: .pipeline_hash:")]

    for p in precisions:
        if no_overlap:
            out[f"{p}_overlap_speedup_wall"] = round(r[f"{p}_no_overlap"]["wall_s"]
                                                     / r[p]["wall_s"], 3)
            diffs = differences(f"{p}_no_overlap", p, {*co.DEFAULT_IGNORE, "overlap"})
            out[f"{p}_overlap_differences"] = len(diffs)
            out[f"{p}_overlap_first_differences"] = diffs[:5]
        if before is not None:
            out[f"{p}_speedup_over_before_wall"] = round(r[f"before_{p}"]["wall_s"]
                                                         / r[p]["wall_s"], 3)
            diffs = differences(f"before_{p}", p, set(co.DEFAULT_IGNORE))
            out[f"{p}_differences_from_before"] = len(diffs)
            out[f"{p}_first_differences_from_before"] = diffs[:5]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["deviation", "speed", "probe", "extract", "batching"],
                    action="append")
    ap.add_argument("--bag", type=Path, default=DATA / "visual_park_30s_seed0.mcap")
    ap.add_argument("--encoder", type=Path,
                    help="For --only extract and batching (a random-vit encoder).")
    ap.add_argument("--before", type=Path, help="Another checkout to extract with, too.")
    ap.add_argument("--repeat", type=int, default=1,
                    help="extract: rounds over every run in turn, medians per run")
    ap.add_argument("--extract-key", default="extract",
                    help="extract: the key of precision.json to write (another keeps the first)")
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"],
                    choices=["fp32", "bf16"], help="extract: the precisions to run")
    ap.add_argument("--skip-no-overlap", action="store_true",
                    help="extract: no runs with visual.overlap=false")
    ap.add_argument("--probe-seconds", type=float, default=30.0)
    ap.add_argument("--probe-method", action="append", choices=["ae", "pca"])
    ap.add_argument("--splits", type=int, default=3)
    ap.add_argument("--probe-set", action="append", default=[], metavar="KEY=VALUE",
                    help="A pipeline override for both precisions of the probe (repeatable).")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--variant", action="append", choices=VARIANTS,
                    help="Variants to time (default all).")
    ap.add_argument("--compile", action="store_true",
                    help="Time torch.compile'd fp32 and bf16 (a child process, --compile-timeout).")
    ap.add_argument("--compile-timeout", type=float, default=600)
    ap.add_argument("--compiled-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ims, source = images(args.frames)
    if args.compiled_child:
        print(json.dumps(speed(ims, args.threads, args.rounds, ["fp32", "bf16"], True)))
        return 0
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "precision.json"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    results["images"] = source
    todo = set(args.only or ["deviation", "speed"])
    if "deviation" in todo:
        la = list(os.getloadavg())
        results["deviation"] = {**deviation(ims, args.threads), "load_avg_before": la,
                                "load_avg_after": list(os.getloadavg())}
    if "probe" in todo:
        results["probe"] = probe(args.probe_seconds, args.probe_method or ["pca", "ae"],
                                 args.splits, args.probe_set)
    if "extract" in todo:
        if args.encoder is None:
            ap.error("--only extract needs --encoder")
        results[args.extract_key] = extract_speed(args.bag, args.encoder, args.before, args.repeat,
                                           not args.skip_no_overlap, tuple(args.precisions))
    if "batching" in todo:
        if args.encoder is None:
            ap.error("--only batching needs --encoder")
        results["batching"] = batching(ims[:8], args.encoder, 1)
    if "speed" in todo:
        results["speed"] = speed(ims, args.threads, args.rounds,
                                 list(args.variant or VARIANTS), False, tuple(args.batch))
    if args.compile:
        cmd = [sys.executable, __file__, "--compiled-child", "--frames", str(args.frames),
               "--threads", str(args.threads), "--rounds", str(args.rounds)]
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.compile_timeout)
            lines = p.stdout.strip().splitlines()
            results["compiled"] = (json.loads(lines[-1]) if p.returncode == 0 and lines else
                                   {"error": (p.stderr.strip().splitlines() or ["?"])[-1]})
        except subprocess.TimeoutExpired:
            results["compiled"] = {"error": f"not finished in {args.compile_timeout:.0f} s"}
        results["compiled"]["wall_s_with_compile"] = round(time.perf_counter() - t0, 1)
    cmd = "python -m bench.bench_precision " + " ".join(sys.argv[1:])
    for key in results:
        if isinstance(results[key], dict):
            results[key].setdefault("command", cmd)
    # re-read: another run of this script may have written other parts meanwhile
    now = json.loads(path.read_text()) if path.exists() else {}
    path.write_text(json.dumps({**now, **results}, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
