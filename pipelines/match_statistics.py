"""Coarse-match statistics of checkpoints on the same pairs, as JSON.

    python pipelines/match_statistics.py \\
        --weights shipped runs/campaign/candidate/model.pt \\
        --scene-info ../shared/data/pose/scannet_sample/scene_info.npz

For each checkpoint and pair set: the co-visible share of the 1/8 grid that the OAPM
predicts (mean of both images), the mutual nearest neighbours of the co-visible
dual-softmax per pair, how many of them lie above each confidence of
:data:`THRESHOLDS`, and quantiles of their confidence. The network's own coarse
confidence (refinement block off, nothing refined in the photos), so two generations
can be compared where they differ in how many matches they keep at the fixed rho.

Pair sets: ``--scenes`` (default the reconstructed ``train_scenes``,
``pipelines/train_scenes.py``), ``--per-scene`` random pairs of each scene's
``pairs.txt`` (seed 0) at the ``Matcher``'s size; and every pair of each
``--scene-info`` file at ``--size`` (the ScanNet protocol's 640x480 by default).
A diagnosis: nothing here decides or tunes anything.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from pathlib import Path

import numpy as np

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.data.scene_info import load_scene_infos
from oamatcher_sfm.eval.export import ResizeConfig, resize_for_protocol
from oamatcher_sfm.io.images import read_image
from oamatcher_sfm.matcher import Matcher, MatcherConfig

ROOT = Path(__file__).resolve().parents[1]
Pair = tuple[Path, Path]
THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5)


def scene_pairs(scenes: Path, per_scene: int, seed: int = 0) -> list[Pair]:
    """``per_scene`` random pairs of every reconstructed scene under ``scenes``."""
    rng, out = random.Random(seed), []
    for scene in sorted(p for p in scenes.iterdir() if (p / "sparse").is_dir()):
        lines = (scene / "pairs.txt").read_text().splitlines()
        names = [line.split() for line in lines if line.strip()]
        for a, b in rng.sample(names, min(per_scene, len(names))):
            out.append((scene / "images" / a, scene / "images" / b))
    return out


def scene_info_pairs(path: Path) -> list[Pair]:
    """Every pair of a LoFTR scene-info file (images beside it)."""
    return [
        (info.path.parent / p.image0, info.path.parent / p.image1)
        for info in load_scene_infos(path)
        for p in info.pairs()
    ]


def statistics(
    matcher: Matcher, pairs: list[Pair], size: tuple[int, int] | None = None
) -> dict:
    """The statistics of the module docstring over ``pairs``, images resized to
    ``size`` (w, h) first when given; ``matcher`` built by :func:`make`."""
    confs, covis, above = [], [], []
    for path0, path1 in pairs:
        images = [read_image(p) for p in (path0, path1)]
        if size is not None:  # as eval-pose resizes for its protocol
            images = [
                resize_for_protocol(im, ResizeConfig(size=size))[0] for im in images
            ]
        out = matcher.match(*images)
        c = out["confidence"]
        confs.append(c)
        covis.append((out["overlap_mask0"].mean() + out["overlap_mask1"].mean()) / 2)
        above.append([int((c > t).sum()) for t in THRESHOLDS])
    every = np.concatenate(confs) if confs else np.zeros(0)
    n = max(len(pairs), 1)
    mean_above = np.mean(above, 0) if above else np.zeros(len(THRESHOLDS))
    quantiles = np.quantile(every, [0.1, 0.5, 0.9]) if len(every) else []
    return {
        "pairs": len(pairs),
        "covisible_share": round(float(np.mean(covis)) if covis else 0.0, 3),
        "mutual_nn_per_pair": round(len(every) / n, 1),
        "per_pair_above": {
            f"{t:g}": round(float(v), 1)
            for t, v in zip(THRESHOLDS, mean_above, strict=True)
        },
        "confidence_q10_q50_q90": [round(float(q), 3) for q in quantiles],
    }


def make(weights: str, threads: int | None = None) -> Matcher:
    """The checkpoint ``weights`` ("shipped": the default) with every mutual nearest
    neighbour kept (rho just above 0) and the refinement block off; fp32."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    conf = MatcherConfig(
        threshold=1e-6, refine=False, precision="fp32", photo_refine=False
    )
    return Matcher(weights=None if weights == "shipped" else weights, conf=conf)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", nargs="+", default=["shipped"])
    p.add_argument("--scenes", type=Path, default=ROOT / "outputs" / "train_scenes")
    p.add_argument("--per-scene", type=int, default=4)
    p.add_argument("--scene-info", type=Path, nargs="*", default=[])
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    named = ("shipped", "random")
    missing = [w for w in args.weights if w not in named and not Path(w).is_file()]
    if missing:  # before the first checkpoint's pairs, not after them
        p.error(
            f"--weights {missing[0]} is not a file; pass .pt files, shipped, random"
        )
    sets: dict[str, tuple[list[Pair], tuple[int, int] | None]] = {}
    if args.scenes.is_dir() and args.per_scene > 0:
        sets[args.scenes.name] = (scene_pairs(args.scenes, args.per_scene), None)
    for path in args.scene_info:
        sets[path.parent.name] = (scene_info_pairs(path), tuple(args.size))
    if not sets:
        print(f"no pairs: {args.scenes} has no reconstructed scene", file=sys.stderr)
        return 1
    result = {}
    for weights in args.weights:
        matcher = make(weights, args.threads)
        result[weights] = {k: statistics(matcher, *v) for k, v in sets.items()}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
