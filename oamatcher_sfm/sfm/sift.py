"""The SIFT baseline in the same pipeline: pycolmap extraction and matching.

The database is made by `io.colmap_db.create_database` (the same cameras and the
same stored frame as for OAMatcher); pycolmap then extracts SIFT into it (COLMAP
reads the stored pixels, so the keypoints are in that frame without mapping) and
matches the pairs. Both matchers see the same pixels: COLMAP reads files of 8
bits per sample as the project does, and is given the project's gray of deeper
ones (`io/images.read_stored_gray`: 12-bit data in a 16-bit PNG it reads dark).
Verification is left to `mapping.verify`, as for OAMatcher, so both matchers see
the same thresholds.

COLMAP's pairs-file reader splits lines at spaces, so the images get plain
aliases (their ids) in the database while it matches, and their names back after.

COLMAP writes the database from its worker threads, and SQLite's full disk there
ends the process (an abort: no sentence, the lock and staging left). So the
images are extracted and the pairs matched in blocks, and before each block the
room is checked (`io/h5.check_space`) for the most it can write.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import DiskFullError
from ..io import colmap_db
from ..io.colmap_db import CameraConfig
from ..io.h5 import check_space
from ..io.images import is_deep, read_stored_gray
from ..io.lists import write_bytes
from ..io.masks import colmap_masks
from .images import ImageInfo
from .merge import Merged
from .pairs import Pair

# COLMAP's rows: a SIFT feature is a keypoint of 6 float32 and a descriptor of
# 128 uint8, a match two uint32 indices. SQLite's write-ahead log keeps about
# 1000 pages of 4 KiB (and the transaction being written) before they go into
# the database file.
FEATURE_BYTES = 6 * 4 + 128
MATCH_BYTES = 2 * 4
LOG_BYTES = 1000 * 4096
IMAGES_PER_BLOCK = 32
PAIRS_PER_BLOCK = 1225  # COLMAP's own block of imported pairs


@dataclass(frozen=True)
class SiftOptions:
    """The database's cameras, the longer side SIFT extracts at (None: COLMAP's
    default) and the user masks (nonzero = ignore, `io/masks.py`)."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    max_image_size: int | None = None
    masks: Path | None = None


def sift_database(
    images: Path,
    infos: list[ImageInfo],
    pairs: Sequence[Pair],
    database: Path,
    options: SiftOptions = SiftOptions(),
) -> Merged:
    """SIFT keypoints and matches of `pairs` into a new `database` (`_extract`);
    with masks, COLMAP-convention copies are written beside the database and
    given to the extractor.

    Returns them as a `Merged` (keypoints in the project convention) for the hloc
    files and the track statistics.
    """
    ids = colmap_db.create_database(database, infos, options.camera)
    _extract(images, infos, database, options)
    _match_pairs(database, ids, pairs)
    merged = Merged()
    with pycolmap.Database.open(str(database)) as db:
        for name, image_id in ids.items():
            kpts = db.read_keypoints(image_id)[:, :2].astype(np.float64)
            merged.keypoints[name] = kpts
            merged.scores[name] = np.ones(len(kpts), np.float32)
        for a, b in pairs:
            m = np.asarray(db.read_matches(ids[a], ids[b]), np.int64).reshape(-1, 2)
            merged.matches[(a, b)] = (m, np.ones(len(m), np.float32))
    for name, kpts in merged.keypoints.items():
        merged.keypoints[name] = colmap_db.from_colmap(kpts)
    return merged


def _extract(
    images: Path, infos: list[ImageInfo], database: Path, options: SiftOptions
) -> None:
    """COLMAP's SIFT extraction of every image into `database`; files of more than
    8 bits per sample are given to it as the project reads them, 8-bit PNGs of
    their gray under their names in a scratch folder beside the database."""
    extraction = pycolmap.FeatureExtractionOptions()
    if options.max_image_size:
        extraction.max_image_size = options.max_image_size
    reader = pycolmap.ImageReaderOptions()
    if options.masks is not None:
        sizes = {i.name: (i.width, i.height) for i in infos}
        out = Path(database).parent / "colmap_masks"
        reader.mask_path = str(colmap_masks(options.masks, list(sizes), sizes, out))
    deep = [i for i in infos if is_deep(i.path)]
    plain = [i.name for i in infos if i not in deep]
    with tempfile.TemporaryDirectory(dir=Path(database).parent) as tmp:
        write_gray_copies(deep, Path(tmp))
        for root, names in ((images, plain), (tmp, [i.name for i in deep])):
            for start in range(0, len(names), IMAGES_PER_BLOCK):
                block = names[start : start + IMAGES_PER_BLOCK]
                check_space(database, features_bytes(len(block), extraction))
                pycolmap.extract_features(
                    str(database),
                    str(root),
                    image_names=block,
                    reader_options=reader,
                    extraction_options=extraction,
                )


def write_gray_copies(infos: list[ImageInfo], folder: Path) -> None:
    """8-bit PNGs of the gray of `infos` as the project reads them, under their
    names in the scratch `folder` (COLMAP tells a format by its bytes, not the
    name).

    Raises:
        DiskFullError: the disk is full, named for the folder `folder` lies in
            (the run's output, where the scratch name means nothing).
    """
    for info in infos:
        _, png = cv2.imencode(".png", read_stored_gray(info.path))
        try:
            write_bytes(folder / info.name, png.tobytes())
        except DiskFullError as err:
            raise DiskFullError(folder.parent) from err


def features_bytes(images: int, options: pycolmap.FeatureExtractionOptions) -> int:
    """The most COLMAP writes for the SIFT of `images` images: `max_num_features`
    keypoints each, with up to `max_num_orientations` descriptors at each, and
    SQLite's log (its pages and one image's transaction)."""
    per_image = options.sift.max_num_features * options.sift.max_num_orientations
    return (images + 1) * per_image * FEATURE_BYTES + LOG_BYTES


def matches_bytes(pairs: Sequence[Pair], keypoints: dict[str, int]) -> int:
    """The most COLMAP writes for the matches of `pairs` (`keypoints`: the
    number of each image's): a match for each keypoint of the smaller image."""
    most = sum(min(keypoints[a], keypoints[b]) for a, b in pairs)
    return most * MATCH_BYTES + LOG_BYTES


def _match_pairs(database: Path, ids: dict[str, int], pairs: Sequence[Pair]) -> None:
    """COLMAP's SIFT matching of `pairs`, through aliases COLMAP's reader parses."""
    with pycolmap.Database.open(str(database)) as db:
        keypoints = {name: db.num_keypoints_for_image(i) for name, i in ids.items()}
    _rename(database, {i: f"{i}.alias" for i in ids.values()})
    try:
        with tempfile.TemporaryDirectory() as tmp:
            listing = Path(tmp) / "pairs.txt"
            for start in range(0, len(pairs), PAIRS_PER_BLOCK):
                block = pairs[start : start + PAIRS_PER_BLOCK]
                check_space(database, matches_bytes(block, keypoints))
                listing.write_text(
                    "".join(f"{ids[a]}.alias {ids[b]}.alias\n" for a, b in block)
                )
                _match_listed(database, listing)
    finally:
        _rename(database, {i: name for name, i in ids.items()})


def _match_listed(database: Path, listing: Path) -> None:
    """COLMAP's SIFT matching of the pairs of aliases in `listing`."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.skip_geometric_verification = True
    pairing = pycolmap.ImportedPairingOptions(match_list_path=str(listing))
    pycolmap.match_image_pairs(
        str(database), matching_options=matching, pairing_options=pairing
    )


def _rename(database: Path, names: dict[int, str]) -> None:
    with pycolmap.Database.open(str(database)) as db:
        for image_id, name in names.items():
            image = db.read_image(image_id)
            image.name = name
            db.update_image(image)
