"""The images of a run: which files are usable, and the pixel frame of each.

Frame decision: the database, `features.h5`, `matches.h5` and `sparse/` are all in
the *stored* (raw) pixel frame, the frame COLMAP itself reads (it does not apply
EXIF orientation). Matching runs on the *upright* image from `io.images.read_image`
(the network is not rotation invariant) and its keypoints are mapped back with
`upright_to_raw`. So `colmap gui`, the undistorter and MVS, which all read the
stored pixels, see cameras and keypoints that fit the files on disk.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import pycolmap

from ..errors import DataError, ImageError
from ..io.images import (
    check_image_file,
    decode_image,
    image_digest,
    is_image_file,
    matched_size,
    upright_to_raw,
)
from ..io.lists import read_lines, split_line, strip_comment
from .output import LOCK_NAME

logger = logging.getLogger(__name__)

MIN_SIDE = 16  # two cells of the matcher's 1/8 grid


@dataclass(frozen=True)
class ImageInfo:
    """One usable image: its name, stored size, EXIF orientation and focal length.

    `width`, `height` are of the stored pixels (as COLMAP reads them);
    `focal` is COLMAP's EXIF focal length in pixels, None without EXIF;
    `digest` the sha256 of the file's bytes, and for files of more than 8 bits
    per sample the reading of their pixels (`io/images.image_digest`): what
    cached matches are keyed on.
    """

    name: str
    path: Path
    width: int
    height: int
    orientation: int = 1
    focal: float | None = None
    digest: str = ""

    @property
    def folder(self) -> str:
        """The folder part of `name` ('' for images at the root)."""
        return self.name.rpartition("/")[0]

    def to_raw(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 2) points of the upright image into the stored frame."""
        return upright_to_raw(points, self.orientation, (self.width, self.height))


def list_image_files(root: Path) -> tuple[list[str], dict[str, str]]:
    """Names of the image files under `root` (sorted) and the other files skipped.
    Hidden files and everything in hidden folders (.thumbnails, .git), named with
    a leading dot below `root`, are left out unnamed, as Python's glob does; so is
    every folder below `root` that holds a run of this project (`run_folder_kind`),
    named once in `skipped` as `folder/`.

    Raises:
        DataError: `root` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"image folder {root} does not exist; pass --images DIR")
    names, skipped = [], {}
    runs: set[tuple[str, ...]] = set()
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root)
        if any(part.startswith(".") for part in relative.parts):
            continue
        if any(relative.parts[:k] in runs for k in range(1, len(relative.parts))):
            continue
        kind = run_folder_kind(path)
        if kind:
            runs.add(relative.parts)
            skipped[f"{relative.as_posix()}/"] = (
                f"the output folder of an oamatcher-sfm {kind} (its pictures are "
                "not photos to match); keep outputs out of the image folder"
            )
            continue
        name = relative.as_posix()
        if not path.is_file():
            why = _not_a_file(path)
            if why:
                skipped[name] = why
            continue
        if is_image_file(path):
            names.append(name)
        else:
            skipped[name] = f"not an image file (extension {path.suffix or 'none'})"
    return names, skipped


RUN_MARKERS = {  # a file only a run of this project writes, and the run's kind
    "reconstruct.log": "reconstruction",
    LOCK_NAME: "run in progress",
    "run-colmap-geometric.sh": "undistorted export",  # COLMAP's undistorter's too
}
EVAL_MARKERS = ("summary.json", "matches.h5")  # an eval run holds both


def run_folder_kind(path: Path, lock: bool = True) -> str | None:
    """What run of this project the folder `path` holds (None: no run, or not a
    plain folder): its pictures, figures and exports are not photos to match.
    `lock=False`: a lock alone makes no run (a training run locks its folder)."""
    if path.is_symlink() or not path.is_dir():
        return None
    for marker, kind in RUN_MARKERS.items():
        if marker == LOCK_NAME and not lock:
            continue
        if (path / marker).is_file():
            return kind
    if all((path / marker).is_file() for marker in EVAL_MARKERS):
        return "evaluation"
    return None


def _not_a_file(path: Path) -> str | None:
    """Why a link found in the folder is not read (None: a plain folder)."""
    if not path.is_symlink():
        return None
    if path.is_dir():
        return (
            "a link to a folder, not followed (links can loop); give that folder "
            "as --images or link its files one by one"
        )
    return "a broken link (its target is missing, or a loop of links); fix or remove it"


def check_names(
    names: Sequence[str], path: Path, what: str, root: Path | None = None
) -> None:
    """Refuse image names not written as a scan of the folder `root` writes them.

    `./a.jpg` and `a.jpg` are one file under two names (two cameras, and h5py
    stores both as `a.jpg`); `..` and absolute names leave the image folder, or
    name a file under it (`within`) another way.

    Raises:
        DataError: the first such name, with the way to write it.
    """
    for name in names:
        plain = PurePosixPath(name)
        outside = plain.is_absolute() or ".." in plain.parts
        if plain.as_posix() == name and not outside:
            continue
        inside = within(name, root) if outside else plain.as_posix()
        how = f"write {inside}" if inside else "keep to the images under it"
        raise DataError(
            f"{what} {path} names the image {name!r}: names are relative to "
            f"--images with '/' between folders and no '.' or '..'; {how}"
        )


def within(name: str, root: Path | None) -> str | None:
    """`name` (absolute, or with `..`, relative to `root`) as the name of a file
    under `root` (`a/b.jpg`); None when it lies outside, or no `root` is given."""
    if root is None:
        return None
    folder = Path(root).resolve()
    try:
        inside = (folder / name).resolve().relative_to(folder)
    except ValueError:
        return None
    return inside.as_posix() if inside.parts else None


def read_image_list(path: Path, root: Path) -> list[str]:
    """Image names from a list file (one per line, relative to `root`, quoted as
    `'#1.jpg'` where needed; blank lines and `#` comments skipped: a `#` at the
    start or after a space), in the file's order, repeats dropped.

    Raises:
        DataError: the list is missing, not text or empty, or names files not
            under `root` (or not as `check_names` wants them).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"image list {path} does not exist; one name per line")
    names = []
    for num, line in enumerate(read_lines(path, "image list"), 1):
        name = _list_entry(line, path, num)
        if name and name not in names:
            names.append(name)
    if not names:
        raise DataError(f"image list {path} names no image; one name per line")
    check_names(names, path, "image list", Path(root))
    missing = [n for n in names if not (Path(root) / n).is_file()]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise DataError(
            f"image list {path} names {len(missing)} files missing from {root}: "
            f"{', '.join(missing[:3])}{more}; names are relative to --images"
        )
    return names


def _list_entry(line: str, path: Path, num: int) -> str:
    """The name on line `num` of an image list ('' for none): the line as written,
    spaces kept, up to a `#` that starts it or follows a space (`a#1.jpg` is a
    name); or one quoted name (`'#1.jpg'`), as `quote_name` writes it.

    Raises:
        DataError: a quoted line that is not one name.
    """
    if line.strip()[:1] not in ("'", '"'):
        return strip_comment(line, quotes=False).strip()
    fields = split_line(line, path, num)
    if len(fields) != 1:
        raise DataError(
            f"line {num} of image list {path} holds {len(fields)} quoted names; "
            "write one name per line"
        )
    return fields[0]


def inspect_image(
    root: Path, name: str, min_side: int = MIN_SIDE, resize_max: int | None = None
) -> ImageInfo:
    """Check that both readers open the image and read its stored-frame facts.

    The file is read once: its bytes are hashed and decoded.

    Raises:
        ImageError: our reader or COLMAP's cannot decode it, they disagree, or a
            side is shorter than `min_side` pixels once its longer side is resized
            to `resize_max` (None: as stored), as it is matched.
    """
    path = check_image_file(Path(root) / name)
    data = path.read_bytes()
    upright = decode_image(data, path)  # ImageError on corrupt / truncated files
    check_matched_size(path, upright.shape[1::-1], min_side, resize_max)
    bitmap = pycolmap.Bitmap.read(str(path), False)
    if bitmap is None or bitmap.width <= 0:
        raise ImageError(path, "COLMAP cannot read it; convert it to JPEG or PNG")
    orientation = bitmap.exif_orientation() or 1  # None without the tag
    orientation = orientation if 1 <= orientation <= 8 else 1
    w, h = bitmap.width, bitmap.height
    expect = (w, h) if orientation <= 4 else (h, w)
    if (upright.shape[1], upright.shape[0]) != expect:
        raise ImageError(
            path,
            f"its upright size {upright.shape[1]}x{upright.shape[0]} does not fit "
            f"the stored size {w}x{h} with EXIF orientation {orientation}; "
            "re-save it without the orientation tag",
        )
    focal = bitmap.exif_focal_length()
    digest = image_digest(data)
    return ImageInfo(name, path, w, h, orientation, focal, digest)


def check_matched_size(
    path: Path, size: tuple[int, int], min_side: int, resize_max: int | None
) -> None:
    """Refuse an image of `size` (w, h) with a side under `min_side` pixels as it is
    matched (longer side at most `resize_max`): a panorama 20000x200 is 320x3 at
    --resize 320, where no match is found.

    Raises:
        ImageError: with the --resize that would keep it, when resizing is why.
    """
    w, h = size
    mw, mh = matched_size(size, resize_max)
    if min(mw, mh) >= min_side:
        return
    if min(w, h) < min_side:
        raise ImageError(
            path,
            f"it is too small to match ({w}x{h}, need {min_side} px or more on "
            "each side)",
        )
    need = -(-min_side * max(w, h) // min(w, h))
    raise ImageError(
        path,
        f"it is too narrow to match at --resize {resize_max} ({w}x{h} is matched "
        f"at {mw}x{mh}, need {min_side} px or more on each side); give --resize "
        f"{need} or more, or crop it into pieces",
    )


def scan_images(
    root: Path,
    names: Sequence[str] | None = None,
    progress: bool = True,
    resize_max: int | None = None,
) -> tuple[list[ImageInfo], dict[str, str]]:
    """Usable images under `root` and `{name: reason}` of every file skipped;
    `resize_max`: the longer side images are matched at (None: as stored)."""
    from tqdm import tqdm

    if names is None:
        names, skipped = list_image_files(root)
    else:
        names, skipped = list(names), {}
    infos = []
    for name in tqdm(names, desc="reading images", disable=not progress):
        try:
            infos.append(inspect_image(root, name, resize_max=resize_max))
        except ImageError as err:
            skipped[name] = err.reason
    warn_skipped(skipped)
    warn_copies(infos)
    return infos, skipped


def warn_skipped(skipped: Mapping[str, str]) -> None:
    """One warning per file skipped (`{name: reason}`), in name order."""
    for name, reason in sorted(skipped.items()):
        logger.warning("skipping %s: %s", name, reason)


def warn_copies(infos: Sequence[ImageInfo]) -> None:
    """Log the groups of names whose files hold the same bytes.

    A copy is matched to its original with no parallax and registered at the same
    place, doubling the weight of every point the photo sees in the adjustment.
    """
    by_digest: dict[str, list[str]] = {}
    for info in infos:
        by_digest.setdefault(info.digest, []).append(info.name)
    copies = [names for names in by_digest.values() if len(names) > 1]
    for names in copies:
        logger.warning(
            "%s hold the same bytes (one photo under %d names): they are matched "
            "with no parallax and registered at the same place; remove the copies "
            "unless that is meant",
            ", ".join(names),
            len(names),
        )
