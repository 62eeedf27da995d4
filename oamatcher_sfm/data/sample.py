"""The embedded sample: a synthetic scene the package renders itself, offline.

`ensure_sample(dest)` writes

    dest/images/000.jpg ...        the views, 640x480 RGB JPEG
    dest/sparse_gt/*.txt           COLMAP text model of the ground truth (pycolmap's
                                   writer): one PINHOLE camera (COLMAP convention,
                                   principal point + 0.5), world-to-camera poses,
                                   no points
    dest/sample.json               version, seed, intrinsics, sha256 of every file

sample.json is written last, so its presence with matching hashes means the sample
is complete; a complete sample is never rewritten. Same seed and same generator code
(its digest is in sample.json), same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import DataError
from ..io.geometry import to_colmap
from . import raster, synthetic, textures

SAMPLE_VERSION = 1


@dataclass(frozen=True)
class SampleConfig:
    """How the sample is made. Changing a default (or the generator code) changes
    the bytes; sample.json records both, so a cached copy made otherwise is
    regenerated. SAMPLE_VERSION names the cache folder and changes only when the
    layout does."""

    num_images: int = 10
    seed: int = 0
    size: tuple[int, int] = (640, 480)  # (width, height)
    hfov_deg: float = 62.0
    radius: float = 5.5  # metres from the look-at point, horizontally
    height: float = 2.2  # camera height above the ground
    arc_deg: float = 70.0  # the cameras span this arc around the scene
    jitter: float = 0.15  # metres, random offsets of centres and targets
    texels_per_m: float = 180.0
    gain_jitter: float = 0.08  # per-view exposure / white balance change
    noise_sigma: float = 2.0  # sensor noise, grey levels
    jpeg_quality: int = 95


def default_sample_dir(num_images: int = 10, seed: int = 0) -> Path:
    """The cache folder the CLI uses: $XDG_CACHE_HOME (or ~/.cache)/oamatcher-sfm."""
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    name = f"sample-v{SAMPLE_VERSION}"
    if (num_images, seed) != (10, 0):
        name += f"-n{num_images}-seed{seed}"
    return root / "oamatcher-sfm" / name


def sample_cameras(
    conf: SampleConfig = SampleConfig(),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The sample's cameras (K OpenCV style, T_w2c), in image order. Cheap."""
    orbit = synthetic.Orbit(
        radius=conf.radius,
        height=conf.height,
        arc_deg=conf.arc_deg,
        jitter=conf.jitter,
        seed=conf.seed + 1,
        size=conf.size,
        hfov_deg=conf.hfov_deg,
    )
    return synthetic.orbit_cameras(conf.num_images, orbit)


def sample_scene(conf: SampleConfig = SampleConfig()) -> synthetic.Scene:
    """The sample's scene, e.g. to render its depth maps or more views (~2 s)."""
    return synthetic.random_scene(conf.seed, texels_per_m=conf.texels_per_m)


def write_model(
    path: Path,
    K: np.ndarray,
    size: tuple[int, int],
    poses: list[tuple[str, np.ndarray]],
) -> None:
    """A COLMAP text model (pycolmap's writer) with one PINHOLE camera, the given
    world-to-camera poses (name, T_w2c) and no points. K is OpenCV style; COLMAP's
    is corner-origin."""
    cx, cy = to_colmap(np.array([K[0, 2], K[1, 2]]))
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=size[0],
        height=size[1],
        params=[K[0, 0], K[1, 1], cx, cy],
        camera_id=1,
    )
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for i, (name, T) in enumerate(poses, start=1):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])
        image = pycolmap.Image(name=name, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, pose)
    path.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(path))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def generator_digest() -> str:
    """sha256 of the code that draws the sample: a cached sample made by other code
    (an older or newer package) is not taken for this one's."""
    h = hashlib.sha256()
    for mod in (raster, synthetic, textures, sys.modules[__name__]):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


def _is_complete(dest: Path, conf: SampleConfig) -> bool:
    try:
        meta = json.loads((dest / "sample.json").read_text())
    except (OSError, ValueError):
        return False
    expected = (SAMPLE_VERSION, _jsonable(conf), generator_digest())
    if (meta.get("version"), meta.get("config"), meta.get("generator")) != expected:
        return False
    files = meta.get("files", {})
    return bool(files) and all(
        (dest / f).is_file() and _sha256(dest / f) == h for f, h in files.items()
    )


def _foreign(dest: Path) -> bool:
    """A non-empty folder that this module did not write."""
    return any(dest.iterdir()) and not (dest / "sample.json").exists()


def _jsonable(conf: SampleConfig) -> dict:
    return json.loads(json.dumps(asdict(conf)))


def _write(dest: Path, conf: SampleConfig) -> None:
    scene, cams = sample_scene(conf), sample_cameras(conf)
    (dest / "images").mkdir(parents=True)
    poses = []
    rng = np.random.default_rng([conf.seed, 2])
    for i, (K, T) in enumerate(cams):
        image, _ = synthetic.render(scene, K, T, conf.size)
        image = synthetic.camera_response(
            image, rng, conf.gain_jitter, conf.noise_sigma
        )
        name = f"{i:03d}.jpg"
        ok, buf = cv2.imencode(
            ".jpg",
            cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, conf.jpeg_quality],
        )
        if not ok:
            raise RuntimeError(f"OpenCV could not encode {name} as JPEG")
        (dest / "images" / name).write_bytes(buf.tobytes())
        poses.append((name, T))
    K = cams[0][0]
    write_model(dest / "sparse_gt", K, conf.size, poses)
    files = sorted(
        p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()
    )
    meta = {
        "version": SAMPLE_VERSION,
        "generator": generator_digest(),
        "config": _jsonable(conf),
        "K_opencv": K.tolist(),
        "colmap_camera": {
            "model": "PINHOLE",
            "width": conf.size[0],
            "height": conf.size[1],
            "params": [float(v) for v in (K[0, 0], K[1, 1], *to_colmap(K[:2, 2]))],
        },
        "files": {f: _sha256(dest / f) for f in files},
    }
    (dest / "sample.json").write_text(json.dumps(meta, indent=1) + "\n")


def ensure_sample(
    dest: Path | None = None, num_images: int = 10, seed: int = 0
) -> Path:
    """Make sure the sample exists in `dest` (default: `default_sample_dir`) and
    return `dest`. A complete sample is left untouched; an incomplete one that this
    function wrote (other seed, version or a damaged file) is replaced as a whole; a
    non-empty folder without sample.json is an error. Written into a temporary
    sibling folder and renamed, so an interrupted run leaves no half sample."""
    conf = SampleConfig(num_images=num_images, seed=seed)
    dest = Path(dest) if dest is not None else default_sample_dir(num_images, seed)
    if _is_complete(dest, conf):
        return dest
    if dest.exists() and (not dest.is_dir() or _foreign(dest)):
        raise DataError(
            f"{dest} exists and is not a sample folder: pass an empty or new folder"
        )
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it private; the sample is not secret
        _write(tmp, conf)
        if _is_complete(dest, conf):  # another process finished first
            return dest
        if dest.exists():
            shutil.rmtree(dest)
        try:
            tmp.rename(dest)
        except OSError:  # lost a race to another process writing the same sample
            if not _is_complete(dest, conf):
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return dest
