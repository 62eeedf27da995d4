"""The files around poses: image folders of runs, query lists and hloc pose files.

Poses are written in hloc's format, `name qw qx qy qz tx ty tz` (cam_from_world);
query lists hold `name` or hloc's `name MODEL WIDTH HEIGHT PARAMS...` lines; names
are quoted as `io/lists.py` says.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DataError
from ..io.colmap_model import summary_of
from ..io.lists import quote_name, read_lines, split_line, write_lines


def image_folder(model: Path, given: Path | None, recorded: Path | None) -> Path | None:
    """The image folder of the model `model`: `given` (--images), else the one its
    run recorded (`io/colmap_model.resolve_model`); None when neither is known.

    Raises:
        DataError: the folder is not there (a recorded relative path is read
            from where the command runs).
    """
    if given is not None:
        if not Path(given).is_dir():
            raise DataError(f"--images {given} is not a folder; pass the image folder")
        return Path(given)
    if recorded is not None and not recorded.is_dir():
        raise DataError(
            f"the image folder {recorded} that {summary_of(Path(model))} "
            "records is not a folder from here (a relative path is read from where "
            "the command runs); pass --images"
        )
    return recorded


def read_query_list(path: Path) -> tuple[list[str], dict[str, pycolmap.Camera]]:
    """Names, and cameras where given, from a query list.

    Lines are `name` or hloc's `name MODEL WIDTH HEIGHT PARAMS...`.

    Raises:
        DataError: the list is missing or not text, or a line has a camera that
            COLMAP does not accept.
    """
    names, cameras = [], {}
    for num, line in enumerate(read_lines(path, "query list"), 1):
        parts = split_line(line, path, num)
        if not parts:
            continue
        names.append(parts[0])
        if len(parts) == 1:
            continue
        try:
            model, w, h = parts[1], int(parts[2]), int(parts[3])
            if w < 1 or h < 1:
                raise ValueError("the width and height must be positive")
            camera = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
            camera.params = [float(p) for p in parts[4:]]
            if not camera.verify_params():
                raise ValueError("wrong number of parameters")
            focal = camera.params[camera.focal_length_idxs()]
            if not np.isfinite(camera.params).all() or (focal <= 0).any():
                raise ValueError("the parameters must be finite, the focal positive")
        except (IndexError, ValueError) as err:
            raise DataError(
                f"line {num} of {path}: `{line.strip()}` is not `name MODEL W H "
                f"PARAMS...` ({err})"
            ) from err
        cameras[parts[0]] = camera
    return names, cameras


def poses_text(poses: Mapping[str, pycolmap.Rigid3d]) -> str:
    """`name qw qx qy qz tx ty tz` per localized query (hloc's format)."""
    lines = []
    for name, pose in poses.items():
        quat = np.asarray(pose.rotation.quat, np.float64)
        x, y, z, w = quat / np.linalg.norm(quat)
        t = pose.translation
        lines.append(f"{quote_name(name)} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]}\n")
    return "".join(lines)


def write_poses(path: Path, poses: Mapping[str, pycolmap.Rigid3d]) -> Path:
    """`poses_text(poses)` written to `path` whole or not at all."""
    return write_lines(path, [poses_text(poses)])


def read_poses(path: Path) -> dict[str, pycolmap.Rigid3d]:
    """Read a poses file written by `write_poses` (or hloc).

    Raises:
        DataError: the file is missing or not text, or a line is not a pose.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"poses file {path} does not exist")
    poses = {}
    for num, line in enumerate(read_lines(path, "poses file"), 1):
        parts = split_line(line, path, num)
        if not parts:
            continue
        try:
            if len(parts) != 8:
                raise ValueError(
                    "1 field" if len(parts) == 1 else f"{len(parts)} fields"
                )
            values = np.array([float(v) for v in parts[1:]])
            if not np.isfinite(values).all():
                raise ValueError("a value is not finite")
            qw, qx, qy, qz, tx, ty, tz = values
            if np.linalg.norm(values[:4]) < 1e-12:
                raise ValueError("the quaternion is zero")
        except ValueError as err:
            raise DataError(
                f"line {num} of {path} is not `name qw qx qy qz tx ty tz` ({err})"
            ) from err
        quat = np.array([qx, qy, qz, qw])
        rot = pycolmap.Rotation3d(quat / np.linalg.norm(quat))
        poses[parts[0]] = pycolmap.Rigid3d(rot, np.array([tx, ty, tz]))
    return poses
