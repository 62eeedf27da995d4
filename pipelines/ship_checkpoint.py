"""Ship a trained checkpoint as the package's default model.

Reads a run's ``model.pt``, stores it in float16 inside the package
(``oamatcher_sfm/weights/oamatcher_default.pt``), checks that the half-precision
copy matches a real pair like the original, and prints JSON with the file's
sha256, size, training step and the agreement (for ``MODEL_CARD.md``).

    python pipelines/ship_checkpoint.py --run runs/default --force
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

from oamatcher_sfm.cli import run_script
from oamatcher_sfm.errors import DataError
from oamatcher_sfm.matcher import DEFAULT_WEIGHTS, Matcher, MatcherConfig
from oamatcher_sfm.model.checkpoint import load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
PAIR = ROOT.parent / "shared" / "data" / "homography" / "graf"


def agreement(a: dict, b: dict, tol: float = 0.5) -> float | None:
    """Fraction of ``a``'s matches that ``b`` also has (both ends within ``tol``);
    None (JSON null) when ``a`` has none."""
    if len(a["keypoints0"]) == 0:
        return None
    hits = 0
    for p0, p1 in zip(a["keypoints0"], a["keypoints1"], strict=True):
        d = np.abs(b["keypoints0"] - p0).max(1) + np.abs(b["keypoints1"] - p1).max(1)
        hits += bool(len(d) and d.min() <= 2 * tol)
    return hits / len(a["keypoints0"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run",
        type=Path,
        default=ROOT / "runs" / "default",
        help="a training run's folder, or the model.pt in it",
    )
    p.add_argument("--dest", type=Path, default=DEFAULT_WEIGHTS)
    p.add_argument("--fp32", action="store_true", help="store float32, not float16")
    p.add_argument("--force", action="store_true", help="replace an existing --dest")
    args = p.parse_args(argv)
    source = args.run if args.run.is_file() else args.run / "model.pt"
    if args.dest.exists() and not args.force:
        # the default --dest is the package's own checkpoint, which the campaign
        # state is stored against: replacing it is never a side effect
        raise DataError(
            f"{args.dest} exists; pass --force to replace it with {source}, or "
            "choose another --dest"
        )
    model, meta = load_checkpoint(source, "cpu")
    extra = dict(meta.get("extra", {}))
    extra["source_sha256"] = meta["sha256"]
    save_checkpoint(args.dest, model, extra=extra, half=not args.fp32)
    conf = MatcherConfig(precision="fp32", photo_refine=False)  # the networks'
    images = (PAIR / "img1.png", PAIR / "img2.png")
    full = Matcher(model=model, conf=conf).match(*images)
    shipped = Matcher(weights=args.dest, conf=conf).match(*images)
    data = args.dest.read_bytes()
    report = {
        "path": str(args.dest),
        "bytes": len(data),
        "file_sha256": hashlib.sha256(data).hexdigest(),
        "tensor_sha256": load_checkpoint(args.dest, "cpu")[1]["sha256"],
        "step": extra.get("step"),
        "params": sum(t.numel() for t in model.parameters()),
        "matches_fp32": len(full["keypoints0"]),
        "matches_shipped": len(shipped["keypoints0"]),
        "agreement_with_fp32": agreement(full, shipped),
        "torch": torch.__version__,
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
