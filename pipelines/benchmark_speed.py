"""Speed and memory of OAMatcher presets against kornia's LoFTR, as JSON.

Every configuration runs in its own subprocess, so ``peak_rss_mb`` (the
process's maximum resident set) is per configuration. Both models get the
same (1, 1, H, W) float input pair (the Graffiti pair of the staged data,
--data, resized; random noise if absent) and random weights. Random weights give
almost no matches above the default thresholds, which would skip the fine
stage, so both coarse thresholds are set to 0 (every mutual nearest neighbour
is refined) and, with ``--oa all`` (default), OAPM keeps every cell: with
random features its masks are arbitrary, and "all cells" is OAMatcher's worst
case for OATM/MPB cost. The number of refined matches is reported.

    python pipelines/benchmark_speed.py                # the full table (slow)
    python pipelines/benchmark_speed.py --sizes 640x480 --presets small
    python pipelines/benchmark_speed.py --real-only     # real pair, real weights

The real-pair rows ("model": "real") time the shipped checkpoint on a Strecha
pair as the `Matcher` runs it, and make every random-weight model refine the
same number of matches it finds, so the fine stages do the work of a real pair.
Their ``shipped_roofline`` counts the shipped run's GFLOP (backbone apart) and
times a 2048^3 float32 GEMM: ``floor_s_at_gemm_peak`` is what the run would take
if every flop ran at this CPU's GEMM rate, the bound kernel tuning cannot beat.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.eval.export import to_json
from oamatcher_sfm.io.lists import check_new, write_text
from oamatcher_sfm.model.oamatcher import MatchOptions
from oamatcher_sfm.options import check_data, positive

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
PAIR = "homography/graf"  # in --data: the input pair (noise if absent)
REAL_PAIR = [f"strecha/fountain-P11/images/000{k}.jpg" for k in (3, 4)]


def _input_pair(w: int, h: int, data: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The Graffiti pair of `data` (random noise if absent) resized to w x h."""
    import cv2

    from oamatcher_sfm.io.images import read_image, to_gray_float

    pair = Path(data) / PAIR
    if (pair / "img1.png").is_file():
        ims = [to_gray_float(read_image(pair / f"img{k}.png")) for k in (1, 2)]
        ims = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in ims]
    else:
        rng = np.random.default_rng(0)
        ims = [rng.random((h, w), dtype=np.float32) for _ in range(2)]
    return tuple(torch.from_numpy(im)[None, None].contiguous() for im in ims)


def _oamatcher(spec: dict):
    from oamatcher_sfm.matcher import prepare_for_inference
    from oamatcher_sfm.model import OAMatcher, preset

    conf = preset(spec["preset"])
    if spec["oa"] == "all":
        conf = conf.replace(overlap__min_keypoints=10**9)
    torch.manual_seed(0)
    model = OAMatcher(conf)
    params = sum(p.numel() for p in model.parameters())
    model = prepare_for_inference(model, torch.device("cpu"), spec["precision"])
    if spec.get("naive"):
        _make_naive()

    def run(x0, x1):
        out = model({"image0": x0, "image1": x1}, MatchOptions(threshold=0.0))
        return out["b_ids"].numel()

    return model, run, params


def _make_naive() -> None:
    """Replace the streamed dual-softmax by the materialised one (memory figure)."""
    from oamatcher_sfm.model import coarse, oamatcher, overlap

    def full(f0, f1, m0, m1, temperature, chunk_size, cache_elements=0):  # noqa: PLR0913 (the signature it stands in for)
        max0, _, max1, _ = overlap.maxima(
            overlap.dual_softmax(f0, f1, m0, m1, temperature)
        )
        return max0, max1

    def mutual(f0, f1, m0, m1, temperature, chunk_size, threshold, cache_elements=0):  # noqa: PLR0913 (the signature it stands in for)
        g = overlap.dual_softmax(f0, f1, m0, m1, temperature)
        max0, arg0, _, arg1 = overlap.maxima(g)
        valid = m0 if m0 is not None else torch.ones_like(max0, dtype=torch.bool)
        return overlap.mutual_matches(max0, arg0, arg1, valid, threshold)

    oamatcher.dual_softmax_maxima = full
    coarse.dual_softmax_mutual = mutual


def _kornia(spec: dict):
    from kornia.feature.loftr import loftr as kl

    cfg = copy.deepcopy(kl.default_cfg)
    cfg["match_coarse"]["thr"] = 0.0
    torch.manual_seed(0)
    model = kl.LoFTR(pretrained=None, config=cfg).eval()
    params = sum(p.numel() for p in model.parameters())

    def run(x0, x1):
        return model({"image0": x0, "image1": x1})["keypoints0"].shape[0]

    return model, run, params


def _flop_counter(run, x0, x1):
    """The FlopCounterMode of one run (totals and per-module counts)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        run(x0, x1)
    return counter


def _flops(run, x0, x1) -> float:
    return _flop_counter(run, x0, x1).get_total_flops() / 1e9


def agreement(spec: dict) -> dict:
    """bf16 vs fp32 on the same input: shared coarse matches, keypoint and mask gaps."""
    from oamatcher_sfm.matcher import prepare_for_inference
    from oamatcher_sfm.model import OAMatcher, preset

    conf = preset(spec["preset"])
    if spec["oa"] == "all":
        conf = conf.replace(overlap__min_keypoints=10**9)
    torch.manual_seed(0)
    base = OAMatcher(conf)
    x0, x1 = _input_pair(*spec["size"], spec["data"])
    outs = {}
    with torch.inference_mode():
        for prec in ("fp32", "bf16"):
            model = prepare_for_inference(
                copy.deepcopy(base), torch.device("cpu"), prec
            )
            options = MatchOptions(threshold=spec["threshold"])
            out = model.match_features(model.extract(x0), model.extract(x1), options)
            outs[prec] = {
                k: v.float() if v.is_floating_point() else v for k, v in out.items()
            }
    a, b = outs["fp32"], outs["bf16"]
    n1 = int(a["prob_map1"][0].numel())
    key_a = (a["i_ids"] * n1 + a["j_ids"]).tolist()
    key_b = (b["i_ids"] * n1 + b["j_ids"]).tolist()
    common = sorted(set(key_a) & set(key_b))
    pos_a = {k: n for n, k in enumerate(key_a)}
    pos_b = {k: n for n, k in enumerate(key_b)}
    ia = torch.tensor([pos_a[k] for k in common], dtype=torch.long)
    ib = torch.tensor([pos_b[k] for k in common], dtype=torch.long)
    gap = (a["keypoints1"][ia] - b["keypoints1"][ib]).norm(dim=1)
    iou = []
    for m in ("overlap_mask0", "overlap_mask1"):
        inter = (a[m] & b[m]).sum().item()
        union = max((a[m] | b[m]).sum().item(), 1)
        iou.append(inter / union)
    prob_gap = (a["prob_map0"] - b["prob_map0"]).abs().max().item()
    return {
        "model": "agreement_bf16_vs_fp32",
        "preset": spec["preset"],
        "oa": spec["oa"],
        "size": "{}x{}".format(*spec["size"]),
        "threshold": spec["threshold"],
        "matches_fp32": len(key_a),
        "matches_bf16": len(key_b),
        "shared_fraction_of_fp32": len(common) / max(len(key_a), 1),
        "keypoint1_gap_px_median": gap.median().item() if len(common) else None,
        "keypoint1_gap_px_p90": gap.quantile(0.9).item() if len(common) else None,
        "overlap_mask_iou": iou,
        "prob_map0_max_abs_gap": prob_gap,
    }


def interleaved(spec: dict) -> dict:
    """Speed ratios with the models' runs alternated in one process.

    On a shared machine the load changes between subprocesses; alternating
    kornia LoFTR and OAMatcher runs round by round (minimum per model) gives
    ratios measured under the same conditions.
    """
    w, h = spec["size"]
    x0, x1 = _input_pair(w, h, spec["data"])
    runs = {"kornia_loftr_fp32": _kornia(spec)[1]}
    for name in spec["presets"]:
        for prec in spec["precisions"]:
            sub = {**spec, "preset": name, "precision": prec}
            runs[f"oamatcher_{name}_{prec}"] = _oamatcher(sub)[1]
    best = dict.fromkeys(runs, float("inf"))
    with torch.inference_mode():
        for run in runs.values():
            run(x0, x1)  # warm-up
        for _ in range(spec["repeats"]):
            for name, run in runs.items():
                t0 = time.perf_counter()
                run(x0, x1)
                best[name] = min(best[name], time.perf_counter() - t0)
    peer = best["kornia_loftr_fp32"]
    return {
        "model": "interleaved",
        "size": f"{w}x{h}",
        "seconds_per_pair": best,
        "speedup_vs_kornia_loftr_fp32": {k: peer / v for k, v in best.items()},
        "threads": torch.get_num_threads(),
    }


# -- real pairs ---------------------------------------------------------------


def _real_pair(w: int, h: int, data: str) -> tuple[torch.Tensor, torch.Tensor]:
    """fountain-P11 0003/0004 of `data` (real photos) resized to w x h, gray in
    [0, 1]."""
    import cv2

    from oamatcher_sfm.io.images import read_image, to_gray_float

    ims = [to_gray_float(read_image(Path(data) / name)) for name in REAL_PAIR]
    ims = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in ims]
    return tuple(torch.from_numpy(im)[None, None].contiguous() for im in ims)


def _distinct_pairs(n0: int, n1: int, m: int, gen: torch.Generator):
    """``m`` (i, j) cell pairs with distinct i and distinct j (a partial matching)."""
    m = min(m, n0, n1)
    i = torch.randperm(n0, generator=gen)[:m]
    j = torch.randperm(n1, generator=gen)[:m]
    return i, j


def _force_oamatcher(model, m: int) -> None:
    """Make MPB return ``m`` matches among the selected cells (random weights find
    few mutual neighbours, so the refinement block would be timed on almost none)."""
    orig = model.mpb.forward

    def forced(f0, f1, valid0, valid1, materialize, threshold=None):  # noqa: PLR0913 (the signature it stands in for)
        out = orig(f0, f1, valid0, valid1, materialize, threshold)
        gen = torch.Generator().manual_seed(0)
        i, j = _distinct_pairs(f0.shape[1], f1.shape[1], m, gen)
        zero = torch.zeros_like(i)
        return {**out, "b": zero, "i": i, "j": j, "confidence": torch.ones(len(i))}

    model.mpb.forward = forced


def _force_kornia(model, m: int) -> None:
    """Make kornia LoFTR's coarse matching keep ``m`` off-border matches."""
    cm = model.coarse_matching
    orig = cm.get_coarse_match

    def forced(conf_matrix, data):
        h0, w0 = data["hw0_c"]
        h1, w1 = data["hw1_c"]
        gen = torch.Generator().manual_seed(0)

        def inner(h, w):
            r = cm.border_rm
            rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            ok = (rows >= r) & (rows < h - r) & (cols >= r) & (cols < w - r)
            return ok.flatten().nonzero()[:, 0]

        c0, c1 = inner(h0, w0), inner(h1, w1)
        i, j = _distinct_pairs(len(c0), len(c1), m, gen)
        fake = torch.zeros_like(conf_matrix)
        fake[0, c0[i], c1[j]] = 1.0
        return orig(fake, data)

    cm.get_coarse_match = forced


def _shipped_run(spec: dict):
    """The shipped checkpoint as `Matcher` prepares it (default precision)."""
    from oamatcher_sfm.matcher import Matcher, MatcherConfig

    conf = MatcherConfig(device="cpu", precision=spec.get("precision", "auto"))
    matcher = Matcher(conf=conf)
    model = matcher.model

    def run(x0, x1):
        f0, f1 = model.extract_pair(x0, x1)
        out = model.match_features(f0, f1, MatchOptions(refine=conf.refine))
        return out["b_ids"].numel()

    return matcher, run


STAGES = ("extract", "eitm", "oapm", "oatm", "mpb", "mrb")


def _timed_stages(model) -> dict[str, float]:
    """Wrap the model's stages with timers; returns the dict they add to."""
    times = dict.fromkeys(STAGES, 0.0)
    owners = {"extract": model, **{s: getattr(model, s) for s in STAGES[1:]}}
    for name, owner in owners.items():
        if owner is None:
            continue
        attr = "extract" if name == "extract" else "forward"
        fn = getattr(owner, attr)

        def timed(*a, _fn=fn, _name=name, **k):
            t0 = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                times[_name] += time.perf_counter() - t0

        setattr(owner, attr, timed)
    return times


def _gemm_peak_gflops(n: int = 2048, repeats: int = 3) -> float:
    """This CPU's float32 GEMM rate at the current thread count (n x n x n)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = float("inf")
    for _ in range(repeats + 1):  # the first one warms up
        t0 = time.perf_counter()
        a @ b.t()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def _roofline(run, x0, x1, seconds: float) -> dict:
    """GFLOP of one run (the backbone's apart), this CPU's GEMM peak and the time
    the run would take at that peak: the floor no kernel tuning can go under."""
    counter = _flop_counter(run, x0, x1)
    total = counter.get_total_flops() / 1e9
    backbone = sum(counter.get_flop_counts().get("ResNetFPN", {}).values()) / 1e9
    peak = _gemm_peak_gflops()
    return {
        "gflop": {"backbone_both_images": backbone, "after_backbone": total - backbone},
        "gemm_peak_gflops": peak,
        "floor_s_at_gemm_peak": total / peak,
        "fraction_of_gemm_peak": total / peak / seconds,
    }


def real(spec: dict) -> dict:
    """Real pair, real weights: the shipped model's match count M on the pair sets
    the workload of the random-weight models (forced to refine M matches too);
    all runs alternate round by round in this process (minimum per model)."""
    w, h = spec["size"]
    x0, x1 = _real_pair(w, h, spec["data"])
    matcher, shipped = _shipped_run(spec)
    with torch.inference_mode():
        m = shipped(x0, x1)
    default = f"shipped_default_{matcher.precision}"
    runs = {default: shipped}
    for prec in spec["precisions"]:
        runs[f"shipped_{prec}"] = _shipped_run({**spec, "precision": prec})[1]
    for prec in spec["precisions"]:
        model, run, _ = _oamatcher({**spec, "preset": "paper", "precision": prec})
        _force_oamatcher(model, m)
        runs[f"paper_random_{prec}"] = run
    kmodel, krun, _ = _kornia(spec)
    _force_kornia(kmodel, m)
    runs["kornia_loftr_fp32"] = krun
    best = dict.fromkeys(runs, float("inf"))
    counts = {}
    with torch.inference_mode():
        for name, run in runs.items():
            counts[name] = run(x0, x1)  # warm-up
        for _ in range(spec["repeats"]):
            for name, run in runs.items():
                t0 = time.perf_counter()
                run(x0, x1)
                best[name] = min(best[name], time.perf_counter() - t0)
    roofline = _roofline(shipped, x0, x1, best[default])
    with torch.inference_mode():
        stages = _timed_stages(matcher.model)
        shipped(x0, x1)
    peer = best["kornia_loftr_fp32"]
    return {
        "model": "real",
        "pair": "fountain-P11 0003-0004",
        "size": f"{w}x{h}",
        "threads": torch.get_num_threads(),
        "shipped_matches": m,
        "refined_matches": counts,
        "seconds_per_pair": best,
        "speedup_vs_kornia_loftr_fp32": {k: peer / v for k, v in best.items()},
        "shipped_stage_seconds": {k: round(v, 4) for k, v in stages.items()},
        "shipped_roofline": roofline,
    }


def worker(spec: dict) -> dict:
    """Measure one configuration in this process; returns the result row."""
    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
    if spec["model"] == "agreement":
        return agreement(spec)
    if spec["model"] == "interleaved":
        return interleaved(spec)
    if spec["model"] == "real":
        return real(spec)
    w, h = spec["size"]
    model, run, params = (_kornia if spec["model"] == "kornia_loftr" else _oamatcher)(
        spec
    )
    x0, x1 = _input_pair(w, h, spec["data"])
    with torch.inference_mode():
        wx0, wx1 = _input_pair(min(w, 320), min(h, 240), spec["data"])
        run(wx0, wx1)  # library warm-up on a small pair
        if spec["repeats"] > 1:
            run(x0, x1)  # and one at this size
        times, matches = [], 0
        for _ in range(spec["repeats"]):
            t0 = time.perf_counter()
            matches = run(x0, x1)
            times.append(time.perf_counter() - t0)
    row = {
        **{k: spec[k] for k in ("model", "preset", "precision", "oa")},
        "size": f"{w}x{h}",
        "params": params,
        "seconds_per_pair": min(times),
        "pairs_per_s": 1.0 / min(times),
        "refined_matches": matches,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
    }
    if spec.get("gflops"):
        row["gflops"] = _flops(run, x0, x1)
        row["gflops_note"] = "FlopCounterMode: 2 per multiply-add (GMACs = half)"
    if spec.get("naive"):
        row["naive_dual_softmax"] = True
    return row


def _available_mb() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def _spawn(spec: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        return {**spec, "error": proc.stderr.strip().splitlines()[-1:] or ["killed"]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--data", type=Path, default=DATA, help="the staged data folder")
    p.add_argument("--sizes", nargs="+", default=["640x480", "1600x1200"])
    p.add_argument("--presets", nargs="+", default=["paper", "small"])
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    p.add_argument("--peer-sizes", nargs="*", default=["640x480"])
    p.add_argument("--naive-size", default="1600x1200", help="'' to skip")
    p.add_argument("--oa", choices=["all", "model"], default="all")
    p.add_argument("--repeats", type=positive, default=3, help="timed runs")
    p.add_argument("--agreement-threshold", type=float, default=0.0)
    p.add_argument("--threads", type=int, default=0, help="0: torch default")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    p.add_argument(
        "--real-only", action="store_true", help="only the real-pair rows (fast)"
    )
    p.add_argument("--real-threads", nargs="+", type=int, default=[1, 2])
    args = p.parse_args(argv)
    if args.out is not None:  # before the runs, not after them
        check_new(args.out, True, "--out")
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return {}
    # the real rows (one per --peer-sizes) read the real pair; the others fall
    # back to noise without the Graffiti pair
    needed = REAL_PAIR if args.peer_sizes else []
    check_data(p, args.data, needed, "the staged data folder")

    def size(s: str) -> list[int]:
        w, h = s.lower().split("x")
        return [int(w), int(h)]

    base = {"oa": args.oa, "threads": args.threads, "data": str(args.data.absolute())}
    rows = []
    for s in args.peer_sizes:
        for threads in args.real_threads:
            spec = {**base, "model": "real", "threads": threads, "size": size(s)}
            spec.update(precisions=args.precisions, repeats=args.repeats)
            rows.append(_spawn(spec))
            print(json.dumps(rows[-1]), file=sys.stderr)
    if args.real_only:
        text = to_json({"results": rows})
        print(text)
        if args.out:
            write_text(args.out, text)
        return {"results": rows}
    for s in args.sizes:
        reps = args.repeats if max(size(s)) <= 1000 else 1
        for name in args.presets:
            for prec in args.precisions:
                spec = {**base, "model": "oamatcher", "preset": name}
                spec.update(precision=prec, size=size(s), repeats=reps)
                spec["gflops"] = prec == "fp32" and max(size(s)) <= 1000
                rows.append(_spawn(spec))
                print(json.dumps(rows[-1]), file=sys.stderr)
        if s in args.peer_sizes:
            spec = {**base, "model": "kornia_loftr", "preset": "outdoor"}
            spec.update(precision="fp32", size=size(s), repeats=reps, gflops=True)
            rows.append(_spawn(spec))
            print(json.dumps(rows[-1]), file=sys.stderr)
    for s in args.peer_sizes:
        spec = {**base, "model": "interleaved", "presets": args.presets}
        spec.update(precisions=args.precisions, size=size(s), repeats=args.repeats)
        rows.append(_spawn(spec))
        print(json.dumps(rows[-1]), file=sys.stderr)
    for s in args.sizes[:1]:
        for oa in ("all", "model"):
            spec = {**base, "model": "agreement", "preset": "paper", "oa": oa}
            spec.update(size=size(s), threshold=args.agreement_threshold)
            rows.append(_spawn(spec))
            print(json.dumps(rows[-1]), file=sys.stderr)
    if args.naive_size:
        w, h = size(args.naive_size)
        need_mb = 4 * ((w // 8) * (h // 8)) ** 2 * 4 / 2**20 + 2048  # ~4 N x N fp32
        spec = {**base, "model": "oamatcher", "preset": "paper", "naive": True}
        spec.update(precision="fp32", size=[w, h], repeats=1)
        if _available_mb() > need_mb:
            rows.append(_spawn(spec))
        else:
            rows.append({**spec, "error": f"skipped: needs ~{need_mb:.0f} MB free"})
    ratios = []
    for peer in (
        r for r in rows if r.get("model") == "kornia_loftr" and "error" not in r
    ):
        for r in rows:
            if r.get("model") == "oamatcher" and r.get("size") == peer["size"]:
                if "error" in r or r.get("naive_dual_softmax"):
                    continue
                ratios.append(
                    {
                        "size": r["size"],
                        "preset": r["preset"],
                        "precision": r["precision"],
                        "speedup_vs_kornia_loftr_fp32": r["pairs_per_s"]
                        / peer["pairs_per_s"],
                        "oamatcher_matches": r["refined_matches"],
                        "kornia_matches": peer["refined_matches"],
                    }
                )
    result = {"results": rows, "ratios": ratios}
    text = to_json(result)
    print(text)
    if args.out:
        write_text(args.out, text)
    return result


if __name__ == "__main__":
    raise SystemExit(run_script(main))
