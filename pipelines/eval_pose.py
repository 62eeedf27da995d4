"""Relative-pose evaluation of SIFT and OAMatcher on the staged pose data.

Runs `oamatcher-sfm eval-pose` for each matcher on the ScanNet sample (ScanNet
protocol, 640x480) and on the Strecha scenes (MegaDepth protocol, longer side
840), one output folder per dataset and matcher, then draws the matchers'
cumulative pose-error curves together and prints one table. Reruns reuse the
match caches (delete a folder to rematch).

    python pipelines/eval_pose.py --weights path/to/checkpoint.pt
    python pipelines/eval_pose.py --matchers sift            # the baseline alone
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from oamatcher_sfm.cli import main as cli
from oamatcher_sfm.cli import run_script
from oamatcher_sfm.io.images import file_digest
from oamatcher_sfm.matcher import MATCHERS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DATASETS = {
    "scannet_sample": (
        "scannet",
        [DATA / "pose" / "scannet_sample" / "scene_info.npz"],
    ),
    "strecha": (
        "megadepth",
        [
            DATA / "strecha" / s / "scene_info.npz"
            for s in ("fountain-P11", "Herz-Jesus-P8")
        ],
    ),
}


def run_name(matcher: str, weights: str | None) -> str:
    """Output folder of a matcher: sift, oamatcher (shipped), oamatcher-random, or
    oamatcher-<folder>-<stem>-<first 8 hex digits of the file's sha256>, so that
    two checkpoints of one folder and file name (x/run/model.pt, y/run/model.pt)
    keep a match cache each (a missing file: no digest, eval-pose names it)."""
    if matcher != "oamatcher" or weights is None:
        return matcher
    if weights == "random":
        return "oamatcher-random"
    path = Path(weights)
    name = f"oamatcher-{path.parent.name}-{path.stem}"
    return f"{name}-{file_digest(path)[:8]}" if path.is_file() else name


def run(
    output: Path, matchers: list[str], weights: str | None, device: str, overwrite: bool
) -> int:
    table = []
    for dataset, (preset, scene_infos) in DATASETS.items():
        runs = []
        for matcher in matchers:
            out = output / dataset / run_name(matcher, weights)
            args = ["eval-pose", "--scene-info", *map(str, scene_infos)]
            args += ["--output", str(out), "--matcher", matcher, "--preset", preset]
            args += ["--device", device, "--save-figures", "--compare", *map(str, runs)]
            if matcher == "oamatcher":
                args += ["--weights", weights] if weights else []
                args += ["--overwrite"] if overwrite else []
            if cli(args) != 0:
                return 1
            runs.append(out)
            summary = json.loads((out / "summary.json").read_text())
            table.append((dataset, run_name(matcher, weights), summary))
    header = "dataset run AUC@5 AUC@10 AUC@20 prec pairs fail matches s/pair"
    lines = [header.split()]
    for dataset, matcher, s in table:
        prec = next(v for k, v in s.items() if k.startswith("precision@"))
        pct = [f"{100 * v:.1f}" for v in (s["auc@5"], s["auc@10"], s["auc@20"], prec)]
        lines.append([dataset, matcher, *pct, str(s["pairs"]), str(s["failures"])])
        lines[-1] += [f"{s['matches_per_pair']:.0f}", f"{s['time_per_pair_s']:.2f}"]
    print()
    for cells in lines:
        print(" ".join(f"{c:>8}" if k > 1 else f"{c:16}" for k, c in enumerate(cells)))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output", type=Path, default=ROOT / "outputs" / "eval")
    parser.add_argument(
        "--matchers", nargs="+", default=["sift", "oamatcher"], choices=MATCHERS
    )
    parser.add_argument(
        "--weights", help="OAMatcher checkpoint (default: the shipped one)"
    )
    parser.add_argument("--device", default="auto")
    parser.add_argument(
        "--overwrite", action="store_true", help="rematch OAMatcher (new checkpoint)"
    )
    args = parser.parse_args(argv)
    return run(args.output, args.matchers, args.weights, args.device, args.overwrite)


if __name__ == "__main__":
    sys.exit(run_script(main))
