"""Training pairs from any COLMAP reconstruction: MegaDepth-style depth supervision.

A scene folder holds ``images/`` and a sparse model (COLMAP binary or text, in
``sparse/0``, ``sparse`` or any sub-folder with ``cameras.bin`` / ``cameras.txt``);
a data folder is one scene or a folder of scenes. From the model's cameras, poses
and 3D points each registered image gets, once, at the network input size:

- a **depth map densified from the model**: the depths of the 3D points it observes
  are splatted and interpolated by normalised convolution (a Gaussian-weighted mean
  of the nearby points' log-depths); pixels far from any point, or where the nearby
  points disagree (a depth edge), stay unknown;
- kept **only where the views agree**: a pixel's depth is warped into the images
  that share most 3D points with it and kept when at least one of them has the
  same depth there (relative tolerance).

Pairs are image pairs that share enough 3D points (co-visibility, the overlap
being shared points over the smaller observation count). An item is then exactly a
:class:`~.megadepth.MegaDepthPairs` item, so the coarse and fine ground truth come
from the depth warp of :func:`~oamatcher_sfm.train.groundtruth.coarse_gt` with its
occlusion check. Distorted cameras are undistorted (pinhole, same calibration
matrix) by :mod:`pycolmap`'s own projection; COLMAP's pixel-corner principal point
becomes the project's pixel-centre one in :func:`_intrinsics` (``io.geometry``).
Images are read as stored (no EXIF turn), the pixel frame COLMAP's cameras describe.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ...errors import DataError, ImageError
from ...io.colmap_model import read_model, resolve_model, run_models
from ...io.geometry import from_colmap, scale_points
from ...io.images import read_image, stored_size, to_gray_float
from ..config import DataConfig
from .megadepth import _fit, scale_intrinsics

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class ColmapDataConfig:
    """Pair selection and depth densification."""

    max_side: int = 640  # network input: longer side, padded to a square
    min_shared: int = DataConfig.min_shared  # --min-shared of `train`
    min_overlap: float = DataConfig.min_overlap  # --min-overlap of `train`
    sigma: float = 0.0125  # reach of the interpolation, fraction of the longer side
    min_weight: float = 0.05  # Gaussian weight below which a pixel stays unknown
    edge_std: float = 0.025  # std of nearby log-depths above which: a depth edge
    agree_rel: float = 0.02  # relative depth agreement between two views
    neighbours: int = 3  # views a depth map is checked against


@dataclass
class View:
    """One registered image in the network frame (``depth`` filled by the scene)."""

    name: str
    path: Path
    K: np.ndarray  # (3, 3) pixel-centre convention, stored image
    T_w2c: np.ndarray  # (4, 4)
    size: tuple[int, int]  # (h, w) network frame, multiple of 8
    scale: tuple[float, float]  # (sx, sy) stored -> network
    camera: object  # pycolmap.Camera of the stored image
    points: np.ndarray  # (P,) int64 ids of the 3D points it observes
    depth: np.ndarray | None = None

    @property
    def K_net(self) -> np.ndarray:
        return scale_intrinsics(self.K, *self.scale)


def find_model(scene: Path) -> Path:
    """The sparse model folder of ``scene`` (``sparse/0`` first): one with its
    cameras and images files."""
    from ...io.colmap_model import is_model  # pycolmap: loaded when used

    for cand in (scene / "sparse" / "0", scene / "sparse"):
        if is_model(cand, with_images=True):
            return cand
    cameras = scene.rglob("cameras.*")
    found = sorted(p.parent for p in cameras if is_model(p.parent, with_images=True))
    if not found:
        raise DataError(
            f"no COLMAP model (cameras/images/points3D .bin or .txt) under {scene}; "
            "run `oamatcher-sfm reconstruct` into it or pass the scene folder."
        )
    return found[0]


def scene_images(scene: Path) -> Path | None:
    """The image folder of ``scene``: its ``images/``, else, for the ``--output`` of
    ``oamatcher-sfm reconstruct`` (or a model folder of one), the image folder its
    ``summary.json`` records; None when there is neither."""
    if (scene / "images").is_dir():
        return scene / "images"
    try:
        _, recorded = resolve_model(scene)
    except DataError:
        return None
    return recorded if recorded is not None and recorded.is_dir() else None


def images_missing(folder: Path) -> str | None:
    """Why ``folder``, which holds a model or is a run (``resolve_model``), has no
    image folder to train on; None for a folder without a model."""
    try:
        model, recorded = resolve_model(folder)
    except DataError:
        return None
    if recorded is not None:
        return (
            f"{folder} is a reconstruction of the images in {recorded}, which is "
            f"not there any more; restore that folder, or put its images in "
            f"{folder / 'images'}"
        )
    return (
        f"{folder} holds a COLMAP model ({model}) but no images/ folder; put the "
        f"images it was made from in {folder / 'images'}"
    )


def scene_folders(root: str | Path, flag: str = "--data") -> list[Path]:
    """``root`` itself when it is a scene (:func:`scene_images`), else its
    sub-folders that are; ``flag``: the option that named ``root``."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(
            f"{flag} {root} is not a folder; point it at a scene folder (images/ + "
            "sparse model) or a folder of them."
        )
    if scene_images(root) is not None:
        return [root]
    why = images_missing(root)
    if why:
        raise DataError(f"{why}.")
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    scenes = [p for p in folders if scene_images(p)]
    for folder in folders:
        why = None if folder in scenes else images_missing(folder)
        if why:
            LOG.warning("%s; training goes on without it", why)
    if not scenes:
        raise DataError(
            f"{root} holds no images/ folder and no scene sub-folder with one; "
            f"point {flag} at a scene (images/ + sparse model), a folder of them "
            "or the --output of `oamatcher-sfm reconstruct`."
        )
    return scenes


def _intrinsics(camera) -> np.ndarray:
    """Pinhole K of a pycolmap camera in the pixel-centre convention."""
    K = np.array(camera.calibration_matrix(), dtype=np.float64)
    K[:2, 2] = from_colmap(K[:2, 2])
    return K


def _pose(image) -> np.ndarray:
    T = np.eye(4)
    T[:3] = np.asarray(image.cam_from_world().matrix())
    return T


def _warn_other_models(scene: Path, model_dir: Path) -> None:
    """Say so when ``scene`` is a run with several models (sparse/1...) and only
    ``model_dir`` is trained on."""
    others = [f"sparse/{m.name}" for m in run_models(scene) if m != model_dir]
    if others:
        LOG.warning(
            "%s: training on the model %s only, not on the run's other models (%s)",
            scene,
            model_dir,
            ", ".join(others),
        )


def load_views(
    scene: Path, max_side: int, flag: str = "--data"
) -> tuple[list[View], dict]:
    """Registered images of ``scene``'s model and ``{point id: xyz}``; ``flag``
    names the option of the data folder in the messages."""
    model_dir = find_model(scene)
    _warn_other_models(scene, model_dir)
    rec = read_model(model_dir)
    images = scene_images(scene)
    xyz = {  # a non-finite point would splat anywhere: left out
        int(pid): np.asarray(p.xyz)
        for pid, p in rec.points3D.items()
        if np.isfinite(p.xyz).all()
    }
    views = []
    for iid in sorted(rec.reg_image_ids()):
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        h, w = int(cam.height), int(cam.width)
        nh, nw = _fit((h, w), max_side)
        ids = [p.point3D_id for p in im.points2D if p.point3D_id in xyz]
        views.append(
            View(
                name=im.name,
                path=images / im.name,
                K=_intrinsics(cam),
                T_w2c=_pose(im),
                size=(nh, nw),
                scale=(nw / w, nh / h),
                camera=cam,
                points=np.unique(np.asarray(ids, dtype=np.int64)),
            )
        )
    check_views(views, model_dir, images, flag)
    return views, xyz


def check_views(
    views: list[View], model_dir: Path, images: Path, flag: str = "--data"
) -> None:
    """Raise a DataError when an image of the model is not on disk, its pose or
    camera is not finite, or its file does not fit its camera (`check_sizes`).

    Checked when the views are loaded, not when a pair is first drawn: there it
    would end a run that has trained for hours, without a checkpoint of its last
    steps.
    """
    missing = [v for v in views if not v.path.is_file()]
    if missing:
        raise DataError(
            f"{len(missing)} of the {len(views)} images of the COLMAP model "
            f"{model_dir} are not in {images} (first: {missing[0].name}); "
            f"restore them or point {flag} at the scene the model was made from."
        )
    bad = [v for v in views if not np.isfinite([*v.K.ravel(), *v.T_w2c.ravel()]).all()]
    if bad:
        raise DataError(
            f"the COLMAP model {model_dir} gives {len(bad)} image(s) a non-finite "
            f"pose or camera (first: {bad[0].name}); repair the model or "
            "reconstruct it again."
        )
    check_sizes(views, model_dir)


def check_sizes(views: list[View], model_dir: Path) -> None:
    """Raise a DataError naming the images whose stored size is not their camera's
    (resized or rotated since the model was made) or whose header is unreadable
    or end cut off (`io/images.stored_size`: headers and file ends only)."""
    wrong = []
    for v in views:
        want = (int(v.camera.width), int(v.camera.height))
        try:
            size = stored_size(v.path)
        except ImageError as err:
            wrong.append(f"{v.name}: {err.reason}")
            continue
        if size != want:
            wrong.append(
                f"{v.name} is {size[0]}x{size[1]} but its camera is {want[0]}x{want[1]}"
            )
    if wrong:
        more = f" and {len(wrong) - 3} more" if len(wrong) > 3 else ""
        raise DataError(
            f"{len(wrong)} of the {len(views)} images of the COLMAP model "
            f"{model_dir} do not fit it: {'; '.join(wrong[:3])}{more}; train on "
            "the images the model was made from (not resized, rotated or damaged "
            "copies), or reconstruct it again"
        )


def covisible_pairs(
    views: list[View], min_shared: int, min_overlap: float
) -> list[tuple[int, int, float]]:
    """(a, b, overlap) for every pair sharing ``min_shared`` points and more."""
    out = []
    for a in range(len(views)):
        for b in range(a + 1, len(views)):
            pa, pb = views[a].points, views[b].points
            shared = np.intersect1d(pa, pb, assume_unique=True).size
            if not len(pa) or not len(pb):
                continue
            overlap = shared / min(len(pa), len(pb))
            if shared >= min_shared and overlap >= min_overlap:
                out.append((a, b, float(overlap)))
    return out


def sparse_depth(view: View, xyz: dict) -> np.ndarray:
    """(h, w) float32: the nearest observed 3D point's depth per pixel, 0 elsewhere."""
    h, w = view.size
    out = np.zeros((h, w), np.float32)
    if not len(view.points):
        return out
    X = np.stack([xyz[int(p)] for p in view.points if int(p) in xyz])
    Xc = X @ view.T_w2c[:3, :3].T + view.T_w2c[:3, 3]
    z = Xc[:, 2]
    front = z > 1e-6
    p = Xc[front] @ view.K_net.T
    uv = np.floor(p[:, :2] / p[:, 2:] + 0.5).astype(np.int64)
    z = z[front]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    flat = np.full(h * w, np.inf, np.float32)
    np.minimum.at(flat, uv[ok, 1] * w + uv[ok, 0], z[ok].astype(np.float32))
    flat[~np.isfinite(flat)] = 0
    return flat.reshape(h, w)


def densify(sparse: np.ndarray, cfg: ColmapDataConfig) -> np.ndarray:
    """Normalised convolution of log-depth; 0 where too far from points or at edges.

    The thresholds were chosen on the embedded sample's SIFT model against its
    rendered depth (``tests/train/test_colmap.py`` checks the result).
    """
    sigma = cfg.sigma * max(sparse.shape)
    known = (sparse > 0).astype(np.float32)
    logd = np.where(sparse > 0, np.log(np.maximum(sparse, 1e-9)), 0).astype(np.float32)

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (0, 0), sigma)

    wsum = blur(known)
    peak = 1.0 / (2 * np.pi * sigma**2)  # weight of one point right here
    ok = wsum > cfg.min_weight * peak
    safe = np.maximum(wsum, 1e-12)
    mean = blur(logd) / safe
    var = blur(logd * logd) / safe - mean * mean
    ok &= var < cfg.edge_std**2
    return np.where(ok, np.exp(mean), 0).astype(np.float32)


def disagreement(a: View, b: View) -> np.ndarray:
    """(h, w) float32: relative difference between ``a``'s depth warped into ``b``
    and ``b``'s depth there; inf where it cannot be checked (no depth in ``a``,
    outside ``b``, no depth in ``b``). Both views need ``depth``."""
    h, w = a.size
    ys, xs = np.nonzero(a.depth > 0)
    err = np.full((h, w), np.inf, np.float32)
    if not len(xs):
        return err
    z = a.depth[ys, xs].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(a.K_net).T
    T = b.T_w2c @ np.linalg.inv(a.T_w2c)
    Xb = (rays * z[:, None]) @ T[:3, :3].T + T[:3, 3]
    p = Xb @ b.K_net.T
    zb = Xb[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(p[:, 0] / p[:, 2] + 0.5)
        v = np.floor(p[:, 1] / p[:, 2] + 0.5)
    hb, wb = b.size
    ok = (zb > 0) & (u >= 0) & (u < wb) & (v >= 0) & (v < hb)
    dz = np.zeros_like(zb)
    dz[ok] = b.depth[v[ok].astype(np.int64), u[ok].astype(np.int64)]
    ok &= dz > 0
    err[ys[ok], xs[ok]] = np.abs(dz[ok] - zb[ok]) / dz[ok]
    return err


def build_depths(
    views: list[View],
    xyz: dict,
    pairs: list[tuple[int, int, float]],
    cfg: ColmapDataConfig,
) -> None:
    """Fill ``view.depth`` of every view: densified, kept where a neighbour agrees."""
    dense = [densify(sparse_depth(v, xyz), cfg) for v in views]
    for v, d in zip(views, dense, strict=True):
        v.depth = d
    ranked: dict[int, list[tuple[float, int]]] = {k: [] for k in range(len(views))}
    for a, b, ov in pairs:
        ranked[a].append((ov, b))
        ranked[b].append((ov, a))
    kept = []
    for k, v in enumerate(views):
        best = np.full(v.size, np.inf, np.float32)
        for _, n in sorted(ranked[k], reverse=True)[: cfg.neighbours]:
            best = np.minimum(best, disagreement(v, views[n]))
        kept.append(np.where(best < cfg.agree_rel, v.depth, 0).astype(np.float32))
    for v, d in zip(views, kept, strict=True):
        v.depth = d


def stored_image(view: View) -> np.ndarray:
    """(H, W) float32 gray of ``view``'s file in the stored pixel frame, the one
    COLMAP's cameras and poses describe (it applies no EXIF orientation).

    Raises:
        DataError: the file's size is not its camera's (resized or rotated since
            the reconstruction), so the model's geometry does not fit its pixels.
    """
    gray = to_gray_float(read_image(view.path, upright=False))
    cam = view.camera
    if gray.shape != (cam.height, cam.width):
        raise DataError(
            f"image {view.path} is {gray.shape[1]}x{gray.shape[0]} but its camera "
            f"in the COLMAP model is {cam.width}x{cam.height}; train on the images "
            "the model was made from (not resized or rotated copies)."
        )
    return gray


def undistort(small: np.ndarray, view: View) -> np.ndarray:
    """``small`` (the stored image resized to the network frame) resampled into
    the pinhole camera of the same K; the maps are computed at the small size."""
    cam = view.camera
    if cam.model_name in ("SIMPLE_PINHOLE", "PINHOLE"):
        return small
    h, w = small.shape
    sx, sy = view.scale
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    stored = scale_points(np.stack([xs.ravel(), ys.ravel()], 1), (1 / sx, 1 / sy))
    rays = np.hstack([stored, np.ones((h * w, 1))]) @ np.linalg.inv(view.K).T
    src = from_colmap(np.asarray(cam.img_from_cam(rays, check_cheirality=False)))
    m = scale_points(src, view.scale).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(
        small, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )


class ColmapScenes:
    """Views, pairs and depths of one or more scene folders (built once)."""

    def __init__(
        self,
        root: str | Path,
        cfg: ColmapDataConfig | None = None,
        flag: str = "--data",
    ):
        """``flag``: the option that named ``root``, for the messages."""
        self.cfg = cfg or ColmapDataConfig()
        self.flag = flag
        if self.cfg.max_side % 8:
            raise ValueError("max_side must be a multiple of 8")
        self.views: list[View] = []
        self.pairs: list[tuple[int, int, float]] = []
        for scene in scene_folders(root, flag):
            views, xyz = load_views(scene, self.cfg.max_side, flag)
            pairs = covisible_pairs(views, self.cfg.min_shared, self.cfg.min_overlap)
            build_depths(views, xyz, pairs, self.cfg)
            base = len(self.views)
            self.views += views
            self.pairs += [(a + base, b + base, ov) for a, b, ov in pairs]
        if not self.pairs:
            raise self._no_pairs(root)

    def _no_pairs(self, root: str | Path) -> DataError:
        """The error when no pair is found: a model without 3D points (poses
        only, as ground truth often is) is told how to get them."""
        if not any(len(v.points) for v in self.views):
            return DataError(
                f"the COLMAP model under {root} has no 3D points (poses only); "
                "triangulate it first (`oamatcher-sfm triangulate --reference "
                f"MODEL --images IMAGES --output OUT`) and pass OUT with {self.flag}."
            )
        cfg = self.cfg
        return DataError(
            f"no image pair in {root} shares {cfg.min_shared} 3D points or more "
            f"with an overlap of {cfg.min_overlap} or more; the reconstruction is "
            "too sparse to train on at these settings (lower --min-shared or "
            "--min-overlap)."
        )

    def view_item(self, k: int) -> dict[str, torch.Tensor]:
        """One view padded to the square network input, MegaDepth keys."""
        v, s = self.views[k], self.cfg.max_side
        h, w = v.size
        gray = stored_image(v)
        small = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
        img = np.zeros((s, s), np.float32)
        img[:h, :w] = undistort(small, v)
        depth = np.zeros((s, s), np.float32)
        depth[:h, :w] = v.depth
        mask = np.zeros((s // 8, s // 8), bool)
        mask[: h // 8, : w // 8] = True
        return {
            "image": torch.from_numpy(img)[None],
            "depth": torch.from_numpy(depth),
            "K": torch.from_numpy(v.K_net).float(),
            "mask": torch.from_numpy(mask),
            "scale": torch.tensor(v.scale, dtype=torch.float32),
        }


class ColmapPairs(torch.utils.data.Dataset):
    """Pairs of :class:`ColmapScenes`; item ``n`` is pair ``perm_e[n % P]`` of epoch
    ``e = n // P`` (seeded). Item keys are those of ``MegaDepthPairs``."""

    def __init__(self, scenes: ColmapScenes, pairs: list[int], seed: int = 0):
        self.scenes = scenes
        self.pairs = list(pairs)
        self.seed = seed

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_of(self, n: int) -> int:
        epoch, k = divmod(int(n), len(self.pairs))
        perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.pairs))
        return self.pairs[int(perm[k])]

    def __getitem__(self, n: int) -> dict:
        a, b, _ = self.scenes.pairs[self.pair_of(n)]
        out: dict = {}
        for s, k in (("0", a), ("1", b)):
            for key, value in self.scenes.view_item(k).items():
                out[f"{key}{s}"] = value
        Ta, Tb = self.scenes.views[a].T_w2c, self.scenes.views[b].T_w2c
        T_0to1 = Tb @ np.linalg.inv(Ta)
        out["T_0to1"] = torch.from_numpy(T_0to1).float()
        out["T_1to0"] = torch.from_numpy(np.linalg.inv(T_0to1)).float()
        out["pair"] = f"{self.scenes.views[a].name}-{self.scenes.views[b].name}"
        out["index"] = int(n)
        return out


def split_pairs(n_pairs: int, val_pairs: int) -> tuple[list[int], list[int]]:
    """(train, validation) pair indices: every tenth pair is held out, at most
    ``val_pairs`` of them (at least one pair always trains)."""
    val = list(range(0, n_pairs, 10))[:val_pairs] if n_pairs > 1 else []
    held = set(val)
    return [k for k in range(n_pairs) if k not in held], val
