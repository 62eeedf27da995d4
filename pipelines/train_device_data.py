"""Copy what ``pipelines/train_device.sh`` trains on into a folder inside the tree.

    python pipelines/train_device_data.py outputs/device_data
    # then, on the device machine (carry outputs/device_data):
    pipelines/train_device.sh outputs/device_data $OUT

``../shared/data`` does not travel to a device machine, so this writes a compact,
git-ignored copy: ``DATA/photos`` (the training photos, their ``val`` folder kept
apart) and ``DATA/scenes/<scene>`` (each reconstructed train scene made by
``pipelines/train_scenes.py``: its images with the longer side at most
``--max-side``, and its sparse model with cameras and 2D points rescaled to them).
Prints the folder's size (the tree that travels is limited to 64 MiB).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]


def copy_photos(src: Path, dest: Path) -> int:
    """Copy the photo tree; returns the number of files."""
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest)
    return sum(1 for p in dest.rglob("*") if p.is_file())


def copy_scene(scene: Path, dest: Path, max_side: int) -> int:
    """Resized images + rescaled model of one scene folder; returns the images."""
    import pycolmap

    from oamatcher_sfm.io.images import read_image
    from oamatcher_sfm.train.datasets.colmap import find_model, scene_images

    rec = pycolmap.Reconstruction(str(find_model(scene)))
    scales = {}
    for cid, cam in rec.cameras.items():
        s = min(1.0, max_side / max(cam.width, cam.height))
        w, h = round(cam.width * s), round(cam.height * s)
        scales[cid] = (w / cam.width, h / cam.height, w, h)
        cam.rescale(w, h)
    (dest / "images").mkdir(parents=True, exist_ok=True)
    for im in rec.images.values():
        sx, sy, w, h = scales[im.camera_id]
        for p in im.points2D:
            p.xy = p.xy * [sx, sy]  # COLMAP's corner convention: exact scaling
        rgb = read_image(scene_images(scene) / im.name, upright=False)
        small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        out = dest / "images" / im.name
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [1, 90])
    model = dest / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    rec.write(str(model))
    return rec.num_reg_images()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path, help="destination folder (git-ignored)")
    p.add_argument(
        "--photos", type=Path, default=ROOT.parent / "shared/data/train_photos"
    )
    p.add_argument("--scenes", type=Path, default=ROOT / "outputs" / "train_scenes")
    p.add_argument("--max-side", type=int, default=840)
    args = p.parse_args(argv)
    n = copy_photos(args.photos, args.data / "photos")
    print(f"photos: {n} files")
    if args.scenes.is_dir():
        from oamatcher_sfm.train.datasets.colmap import scene_folders

        for scene in scene_folders(args.scenes, "--scenes"):
            k = copy_scene(scene, args.data / "scenes" / scene.name, args.max_side)
            print(f"scene {scene.name}: {k} images")
    size = sum(f.stat().st_size for f in args.data.rglob("*") if f.is_file())
    print(f"{args.data}: {size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
