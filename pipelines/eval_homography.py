"""Homography evaluation of SIFT and OAMatcher on the staged homography pairs.

Runs `oamatcher-sfm eval-homography` on ``../shared/data/homography`` (the graf
and homogr sequences, reported overall and per sequence), one output folder per
matcher, the corner-error curves drawn together, and prints one table. Reruns
reuse the match caches.

    python pipelines/eval_homography.py --weights path/to/checkpoint.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval_pose import run_name  # this folder, the first entry of sys.path

from oamatcher_sfm.cli import main as cli
from oamatcher_sfm.cli import run_script
from oamatcher_sfm.matcher import MATCHERS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "homography"


def run(
    output: Path, matchers: list[str], weights: str | None, device: str, overwrite: bool
) -> int:
    rows, runs = [], []
    for matcher in matchers:
        out = output / "homography" / run_name(matcher, weights)
        args = ["eval-homography", "--data", str(DATA), "--output", str(out)]
        args += ["--matcher", matcher, "--device", device, "--save-figures"]
        args += ["--compare", *map(str, runs)]
        if matcher == "oamatcher":
            args += ["--weights", weights] if weights else []
            args += ["--overwrite"] if overwrite else []
        if cli(args) != 0:
            return 1
        runs.append(out)
        summary = json.loads((out / "summary.json").read_text())
        name = run_name(matcher, weights)
        rows.append((name, "all", summary))
        rows += [(name, seq, s) for seq, s in summary["per_sequence"].items()]
    head = ["run", "sequence", "pairs", "corner<1/3/5", "covis<1/3/5", "mma@1/3/5"]
    lines = [[*head, "matches"]]
    for matcher, seq, s in rows:
        corner = "/".join(f"{100 * s[f'corner<{t}px']:.0f}" for t in (1, 3, 5))
        covis = "/".join(f"{100 * s[f'covisible<{t}px']:.0f}" for t in (1, 3, 5))
        mma = "/".join(f"{100 * s[f'mean_mma@{t}px']:.0f}" for t in (1, 3, 5))
        lines.append([matcher, seq, str(s["pairs"]), corner, covis, mma])
        lines[-1].append(f"{s['mean_num_matches']:.0f}")
    print()
    for cells in lines:
        print(" ".join(f"{c:>12}" if k > 1 else f"{c:16}" for k, c in enumerate(cells)))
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
