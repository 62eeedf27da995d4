"""`--upright search` on rotated copies of Strecha pairs: matches, pose AUC, time.

For each pair of the scene-info files of two Strecha scenes (in --data), image 1
is turned clockwise by 90, 180 or 270 degrees (cycling over the pairs) and
matched against image 0 three ways:
`upright` (the unturned pair: the ceiling), `exif` (the turned copy as it is, what
a run without search does) and `search` (`sfm/upright.py`). Keypoints of image 1
are mapped back into its unturned frame, then the pose protocol of `eval-pose`
(MegaDepth settings) scores them. Prints JSON.

    python pipelines/benchmark_upright.py --max-pairs 12 --resize 640
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.data.scene_info import load_scene_infos
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.eval.export import to_json
from oamatcher_sfm.eval.pose import evaluate_pair, megadepth, summarize
from oamatcher_sfm.io.geometry import f_inliers, turn, unturn_points
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.matcher import make_matcher
from oamatcher_sfm.options import check_data, pixels, positive
from oamatcher_sfm.sfm.upright import UprightConfig, search_turns

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "strecha"
SCENES = [f"{s}/scene_info.npz" for s in ("fountain-P11", "Herz-Jesus-P8")]


def match_three_ways(matcher, image0, image1, k: int, conf: UprightConfig) -> dict:
    """{variant: (matches with keypoints1 in image 1's unturned frame, seconds)}."""
    h, w = image1.shape[:2]
    turned = turn(image1, k)
    tw, th = turned.shape[1], turned.shape[0]
    scale = max(1.0, max(w, h) / matcher.conf.resize_max)
    out = {}
    start = time.perf_counter()
    out["upright"] = (matcher.match(image0, image1), time.perf_counter() - start)
    start = time.perf_counter()
    plain = matcher.match(image0, turned)
    elapsed = time.perf_counter() - start
    back = dict(plain, keypoints1=unturn_points(plain["keypoints1"], k, (w, h)))
    out["exif"] = (back, elapsed)

    def match_turned(j: int) -> dict:  # image 1 turned by j from `turned`
        return matcher.match(image0, turn(turned, j))

    start = time.perf_counter()
    found = search_turns(plain, match_turned, (tw, th), conf, scale)
    kp1 = unturn_points(found.matches["keypoints1"], k, (w, h))
    out["search"] = (
        dict(found.matches, keypoints1=kp1),
        elapsed + time.perf_counter() - start,
    )
    out["turn_found"] = found.turn
    start = time.perf_counter()
    m = out["upright"][0]
    check = f_inliers(m["keypoints0"], m["keypoints1"], conf.ransac_px * scale)
    out["upright_check"] = (check, time.perf_counter() - start)
    return out


def scene_pairs(data: Path, max_pairs: int) -> list[tuple[Path, Any]]:
    """(image root, pair) of the first `max_pairs` pairs of each scene of `SCENES`
    under `data`.

    Raises:
        DataError: the scene-info files hold no pair.
    """
    pairs = [
        (info.path.parent, pair)
        for name in SCENES
        for info in load_scene_infos(data / name)
        for pair in info.pairs()[:max_pairs]
    ]
    if not pairs:
        raise DataError(
            f"the scene-info files {', '.join(SCENES)} under --data {data} hold no "
            "image pair (empty pair_infos); stage the Strecha scenes again"
        )
    return pairs


def run(args) -> dict:
    pairs = scene_pairs(args.data, args.max_pairs)  # before the checkpoint loads
    matcher = make_matcher("oamatcher", args.weights, args.device, args.resize)
    conf = UprightConfig(mode="search", min_inliers=args.min_inliers)
    protocol = megadepth()
    rows: dict[str, list] = {"upright": [], "exif": [], "search": []}
    found, checks = [], []
    for n, (root, pair) in enumerate(pairs):
        k = 1 + n % 3
        image0 = read_image(root / pair.image0)
        image1 = read_image(root / pair.image1)
        res = match_three_ways(matcher, image0, image1, k, conf)
        found.append(int((res.pop("turn_found") + k) % 4 == 0))
        checks.append(res.pop("upright_check"))
        for name, (m, seconds) in res.items():
            row = evaluate_pair({**m, "time_s": seconds}, pair, protocol)
            rows[name].append({key: v for key, v in row.items() if key[0] != "_"})
    out = {name: summarize(r, protocol) for name, r in rows.items()}
    out["turn_recovered"] = f"{sum(found)} of {len(found)}"
    # On the unturned pairs: how many search would retry, and what the check costs.
    retried = sum(c < conf.min_inliers for c, _ in checks)
    out["upright_pairs_retried"] = f"{retried} of {len(checks)}"
    out["upright_min_f_inliers"] = min(c for c, _ in checks)
    out["check_time_ms"] = 1000 * float(np.mean([t for _, t in checks]))
    out["command"] = "python pipelines/benchmark_upright.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None
    )
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA, help="the Strecha scenes")
    p.add_argument("--weights", help="checkpoint (default: the shipped one)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--resize", type=pixels, default=640)
    p.add_argument(
        "--max-pairs", type=positive, default=6, help="first N pairs per scene"
    )
    p.add_argument("--min-inliers", type=int, default=UprightConfig().min_inliers)
    args = p.parse_args(argv)
    # before the checkpoint is loaded
    check_data(p, args.data, SCENES, "the staged strecha folder")
    print(to_json(run(args)))


if __name__ == "__main__":
    raise SystemExit(run_script(main))
