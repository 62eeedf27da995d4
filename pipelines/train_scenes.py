"""Reconstruct real photo collections with the project's own SfM, then train on them.

    python pipelines/train_scenes.py --reconstruct-only
    python pipelines/train_scenes.py --out runs/scenes --steps 200 --threads 1

Each ``<scenes>/<scene>/images`` (default ``../shared/data/train_scenes``; never an
evaluation scene) is reconstructed by ``reconstruct`` (SIFT by default, or
``--matcher oamatcher --weights X`` once the matcher beats it) into
``<work>/<scene>`` (default ``outputs/train_scenes``, git-ignored), which then holds
``images`` (a link to the photos) beside ``sparse/0``: a scene folder of
``oamatcher-sfm train --preset colmap``. A finished scene is not reconstructed
again. ``<work>/scenes.json`` lists registered images and points per scene. Every
option that is not one of this script's is passed on to ``oamatcher-sfm train``
(``--data`` is ``<work>``; the preset ``colmap`` unless ``--preset`` says otherwise).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

from oamatcher_sfm.cli import main as cli_main
from oamatcher_sfm.cli import run_script
from oamatcher_sfm.sfm.reconstruct import ReconstructConfig, reconstruct

LOG = logging.getLogger("train_scenes")


def reconstruct_scene(
    images: Path, out: Path, conf: ReconstructConfig, retry: bool = False
) -> dict:
    """Summary of ``out``'s reconstruction, made now unless it is finished (or
    failed before, unless ``retry``)."""
    summary_path = out / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("finished"):
            LOG.info("%s: reconstructed before, kept", out)
            return summary
        if summary.get("error") and not retry:
            raise RuntimeError(f"failed before: {summary['error']} (--retry-failed)")
    summary = reconstruct(images, out, replace(conf, overwrite=True))
    link = out / "images"
    if not link.exists():
        link.symlink_to(images.resolve(), target_is_directory=True)
    return summary


def reconstruct_all(
    scenes: Path, work: Path, conf: ReconstructConfig, retry: bool = False
) -> dict:
    """Reconstruct every scene of ``scenes``; returns (and writes) the counts."""
    folders = sorted(p for p in scenes.iterdir() if (p / "images").is_dir())
    if not folders:
        raise SystemExit(f"no <scene>/images folder in {scenes}; pass --scenes.")
    counts = {}
    for folder in folders:
        try:
            s = reconstruct_scene(folder / "images", work / folder.name, conf, retry)
        except Exception as err:  # one failed scene must not stop the others
            LOG.error("%s: reconstruction failed (%s)", folder.name, err)
            counts[folder.name] = {"error": str(err)}
            continue
        counts[folder.name] = {
            "images": s.get("images_usable"),
            "registered": s.get("registered"),
            "points3D": s.get("points3D"),
            "mean_track_length": s.get("mean_track_length"),
            "minutes": round(sum(s.get("time_s", {}).values()) / 60, 1),
        }
        LOG.info("%s: %s", folder.name, counts[folder.name])
    (work / "scenes.json").write_text(json.dumps(counts, indent=1) + "\n")
    return counts


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=Path, default=Path("../shared/data/train_scenes"))
    p.add_argument("--work", type=Path, default=Path("outputs/train_scenes"))
    p.add_argument("--matcher", default="sift", choices=["sift", "oamatcher"])
    p.add_argument("--weights", help="oamatcher weights (default: the shipped ones)")
    p.add_argument("--reconstruct-only", action="store_true")
    p.add_argument("--retry-failed", action="store_true", help="rerun failed scenes")
    return p.parse_known_args(argv)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s")
    args, train_args = parse(sys.argv[1:] if argv is None else argv)
    args.work.mkdir(parents=True, exist_ok=True)
    conf = ReconstructConfig(matcher=args.matcher, weights=args.weights, progress=False)
    counts = reconstruct_all(args.scenes, args.work, conf, args.retry_failed)
    print(json.dumps(counts, indent=1))
    if args.reconstruct_only:
        return 0
    preset = [] if "--preset" in train_args else ["--preset", "colmap"]
    return cli_main(["train", *preset, "--data", str(args.work), *train_args])


if __name__ == "__main__":
    sys.exit(run_script(main))
