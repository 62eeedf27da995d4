"""One call that trains: datasets, model, validation and trainer from a TrainConfig.

Used by ``oamatcher-sfm train`` and ``pipelines/train_*.py``; works in a plain
process and under ``torchrun`` (one process per GPU or CPU worker). A run resumes
from ``out_dir/last.pt`` when it exists, otherwise starts from ``init`` weights (a
model checkpoint) or from random weights. `main` is ``oamatcher-sfm train``.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError, DataError
from ..memory import retain_freed_memory
from .config import TrainConfig
from .distributed import DistContext, QuietExit, agreed, cleanup, reporting, setup
from .optim import resolve_precision
from .trainer import TrainData, Trainer, trim_logs

LOG = logging.getLogger(__name__)
VAL_SEED = 1_000_003  # validation pairs never share a seed with training pairs


def build_model_config(cfg: TrainConfig):
    """The network config of the run: the preset, with the training cap of refined
    matches replaced when ``cfg.max_matches_train`` > 0."""
    from ..model.config import preset

    conf = preset(cfg.model_preset)
    if cfg.max_matches_train > 0:
        conf = conf.replace(matching__max_matches_train=cfg.max_matches_train)
    return conf


def build_datasets(cfg: TrainConfig) -> tuple[torch.utils.data.Dataset, list[dict]]:
    """(training dataset, held-out validation items) for ``cfg.data``."""
    d = cfg.data
    seed = cfg.trainer.seed
    if "+" in d.kind:
        return mixed_datasets(cfg)
    if d.kind == "synthetic":
        from .datasets.synthetic import SyntheticConfig, SyntheticDepthPairs

        sconf = SyntheticConfig(height=d.height, width=d.width)
        synth = SyntheticDepthPairs(sconf, seed=seed)
        val = SyntheticDepthPairs(sconf, seed=seed + VAL_SEED)
        return synth, [val[n] for n in range(d.val_pairs)]
    if d.kind == "homography":
        from .datasets.homography import HomographyConfig, HomographyPairs, list_photos

        hcfg = HomographyConfig(
            height=d.height,
            width=d.width,
            max_rotation=d.rotation,
            scale=d.scale,
            perspective=d.perspective,
        )
        root = Path(d.root)
        if d.val_folder and (root / d.val_folder).is_dir():
            train = list_photos(root, exclude=d.val_folder)
            val = list_photos(root, only=d.val_folder)
        else:  # any photo folder: every tenth photo is held out
            photos = list_photos(root)
            # a folder of one photo has nothing left to hold out: it trains on it
            train = [p for k, p in enumerate(photos) if k % 10] or photos
            val = [p for k, p in enumerate(photos) if not k % 10]
            if train == val and d.val_pairs:
                LOG.warning(
                    "%s holds one photo: the validation pairs are made of the "
                    "photo trained on, so they tell how well it is learnt, not "
                    "how the network does on other photos",
                    root,
                )
        train_ds = HomographyPairs(train, hcfg, seed=seed)
        train_ds[0]  # noqa: B018 (no usable photo: one sentence before anything)
        return train_ds, held_out_pairs(val, hcfg, seed + VAL_SEED, d.val_pairs)
    if d.kind == "megadepth":
        from .datasets.megadepth import MegaDepthConfig, MegaDepthPairs

        if not d.scene_info:
            raise DataError("MegaDepth training needs --scene-info <npz file/folder>.")
        mconf = MegaDepthConfig(max_side=d.max_side)
        ds = MegaDepthPairs(d.scene_info, d.root, mconf, seed=seed)
        # Validation: the last val_pairs pairs in file order, never trained on.
        n_val = min(d.val_pairs, len(ds) // 10)
        val_pairs = ds.pairs[len(ds) - n_val :]
        ds.pairs = ds.pairs[: len(ds) - n_val]
        in_order = replace(mconf, shuffle=False)
        val_ds = MegaDepthPairs(d.scene_info, d.root, in_order)
        val_ds.pairs = val_pairs
        return ds, [val_ds[n] for n in range(n_val)]
    if d.kind == "colmap":
        return colmap_datasets(cfg)
    raise DataError(
        f"unknown data kind '{d.kind}'; use homography, synthetic, megadepth or "
        "colmap, or several joined by '+' (e.g. homography+synthetic)."
    )


def held_out_pairs(photos: list[Path], hcfg, seed: int, count: int) -> list[dict]:
    """``count`` validation pairs of the held-out ``photos``; none, with a
    warning, when no photo of them can be used (the run is not validated)."""
    from .datasets.homography import MIN_SIDE, HomographyPairs

    val_ds = HomographyPairs(photos, hcfg, seed=seed)
    try:
        return [val_ds[n] for n in range(count)]
    except DataError:
        LOG.warning(
            "no validation pairs: none of the %d held-out photos (first: %s) is "
            "readable and %d px a side or more",
            *(len(photos), photos[0], MIN_SIDE),
        )
        return []


def mixed_datasets(cfg: TrainConfig) -> tuple[torch.utils.data.Dataset, list[dict]]:
    """Kinds joined by '+' alternate batch by batch; validation uses the last
    kind with depth and poses (pose AUC), or the homography pairs if none has."""
    from .datasets.synthetic import AlternatingPairs

    kinds = cfg.data.kind.split("+")
    parts = [build_datasets(cfg.replace(data__kind=k)) for k in kinds]
    depth = [p for k, p in zip(kinds, parts, strict=True) if k != "homography"]
    val_items = (depth or parts)[-1][1]
    datasets = [p[0] for p in parts]
    return AlternatingPairs(datasets, cfg.trainer.batch_size), val_items


def colmap_datasets(cfg: TrainConfig) -> tuple[torch.utils.data.Dataset, list[dict]]:
    """Pairs of the COLMAP scenes under ``cfg.data.scenes`` (else ``root``); every
    tenth pair is held out for validation (at most ``val_pairs``)."""
    from .datasets.colmap import (
        ColmapDataConfig,
        ColmapPairs,
        ColmapScenes,
        split_pairs,
    )

    root = cfg.data.scenes or cfg.data.root
    if not root:
        raise DataError("COLMAP training needs --data (or --scenes) <scene folder>.")
    data = cfg.data
    scenes = ColmapScenes(
        root,
        ColmapDataConfig(
            max_side=data.max_side,
            min_shared=data.min_shared,
            min_overlap=data.min_overlap,
        ),
        flag="--scenes" if cfg.data.scenes else "--data",
    )
    train_ids, val_ids = split_pairs(len(scenes.pairs), cfg.data.val_pairs)
    n_views, n_pairs = len(scenes.views), len(scenes.pairs)
    LOG.info("COLMAP data: %d views, %d pairs", n_views, n_pairs)
    val = ColmapPairs(scenes, val_ids, seed=cfg.trainer.seed)
    val_items = [val[n] for n in range(len(val_ids))]
    return ColmapPairs(scenes, train_ids, seed=cfg.trainer.seed), val_items


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    init: str | Path | None = None,
    device: str = "auto",
) -> Path:
    """Train (or resume) into ``out_dir``; returns the path of ``model.pt``.

    Under torchrun only rank 0 reports: the other ranks log errors only, and
    leave with :class:`QuietExit` where rank 0 (or the first rank that failed
    to set up) says why the run ended."""
    ctx: DistContext = setup(device)
    out_dir = Path(out_dir)
    package_log = logging.getLogger("oamatcher_sfm")
    level = package_log.level
    if not ctx.main:  # every rank would say the same
        package_log.setLevel(logging.ERROR)
    try:
        with ExitStack() as stack:
            run = agreed(ctx, lambda: _prepare(stack, cfg, out_dir, init, ctx))
            return _fit(run, out_dir, ctx)
    except KeyboardInterrupt:
        if ctx.main:
            raise
        raise QuietExit(130) from None
    finally:
        package_log.setLevel(level)
        cleanup()


@dataclass(frozen=True)
class _Run:
    """What :func:`_prepare` makes of the config before the ranks meet."""

    cfg: TrainConfig
    model: torch.nn.Module
    data: TrainData


def _prepare(
    stack: ExitStack,
    cfg: TrainConfig,
    out_dir: Path,
    init: str | Path | None,
    ctx: DistContext,
) -> _Run:
    """The run folder locked (rank 0), the checks of what it holds, the model
    and the data; nothing here talks to the other ranks."""
    from ..model.oamatcher import OAMatcher
    from .trainer import load_init_weights

    if ctx.main:
        check_out(cfg, out_dir)
        stack.enter_context(run_folder(out_dir))
    prec = resolve_precision(cfg.trainer.precision, ctx.device)
    cfg = cfg.replace(trainer__precision=prec)  # the log and checkpoint say which
    torch.manual_seed(cfg.trainer.seed)
    model = OAMatcher(build_model_config(cfg))
    last = out_dir / "last.pt"
    if not last.exists() and (out_dir / "model.pt").exists():
        raise DataError(
            f"{out_dir} holds a model.pt but no last.pt to resume from, and "
            "a new run would replace it; choose another --out (with --init "
            f"{out_dir / 'model.pt'} to start from it)."
        )
    if init and not Path(init).is_file():
        raise CheckpointError(
            f"--init {init} is not a file; give a model.pt (the shipped one, a "
            "run's) or a run's last.pt, or leave --init out to start from random "
            "weights."
        )
    if init and last.exists():
        LOG.info("resuming %s: --init %s served the run's start only", last, init)
    elif init:
        LOG.info("initialised from %s", load_init_weights(model, init))
    dataset, val_items = build_datasets(cfg)
    validate = make_validation(cfg, val_items, ctx.device) if val_items else None
    if not val_items and cfg.trainer.validate_every:
        # metrics of no pair would read as a model that matches nothing
        LOG.warning("no validation pairs in the data: the run is not validated")
    return _Run(cfg, model, TrainData(dataset, validate))


def _fit(run: _Run, out_dir: Path, ctx: DistContext) -> Path:
    """Resume from ``last.pt`` if there is one, then train to the end."""
    cfg, last = run.cfg, out_dir / "last.pt"
    trainer = Trainer(run.model, cfg, out_dir, run.data, ctx)
    if last.exists():
        agreed(ctx, lambda: trainer.load(last))
        _say_resumed(trainer, cfg, last)
    if ctx.main:
        trim_logs(out_dir, trainer.step)
    LOG.info(
        "training %s (%s) on %s, precision %s, world %d, from step %d",
        cfg.model_preset,
        cfg.data.kind,
        ctx.device,
        cfg.trainer.precision,
        ctx.world,
        trainer.step,
    )
    trainer.fit()
    if trainer.interrupted:  # saved: the CLI says how to resume
        raise KeyboardInterrupt
    return out_dir / "model.pt"


def _say_resumed(trainer: Trainer, cfg: TrainConfig, last: Path) -> None:
    """Log the step a run resumes at, the settings it changes, and that there is
    nothing to train when it is at ``--steps`` already."""
    LOG.info("resumed %s at step %d", last, trainer.step)
    changed = config_changes(trainer.resumed_config, cfg.to_dict())
    if changed:
        LOG.warning(
            "%s was trained to step %d with %s; it continues with %s",
            last,
            trainer.step,
            ", ".join(f"{k}={old!r}" for k, old, _ in changed),
            ", ".join(f"{k}={new!r}" for k, _, new in changed),
        )
    _say_world_changed(trainer, cfg, last)
    if trainer.step >= cfg.trainer.max_steps:
        LOG.warning(
            "%s is at step %d and --steps is %d: nothing to train (raise "
            "--steps to go on; its model.pt is kept as it is)",
            *(last, trainer.step, cfg.trainer.max_steps),
        )


def _say_world_changed(trainer: Trainer, cfg: TrainConfig, last: Path) -> None:
    """Warn when a run resumes on another number of processes than it was
    trained on: the pairs of a step (the batch of the gradient) change with it."""
    before, now = trainer.resumed_world, trainer.world
    if before is None or before == now:
        return
    batch = (trainer.resumed_config or {}).get("trainer", {}).get("batch_size")
    LOG.warning(
        "%s was trained on %d process(es) and continues on %d: a step takes %d "
        "pair(s) instead of %d, at the same learning rate",
        *(last, before, now, now * cfg.trainer.batch_size),
        before * (batch or cfg.trainer.batch_size),
    )


# what a rerun may change without a word: how long, how often, how many workers
FREE_ON_RESUME = {
    "trainer.max_steps",
    "trainer.until",
    "trainer.max_minutes",
    "trainer.checkpoint_every_s",
    "trainer.validate_every",
    "trainer.log_every",
    "data.num_workers",
}
_PATHS = {"data.root", "data.scenes", "data.scene_info"}


def config_changes(before: dict | None, after: dict) -> list[tuple[str, Any, Any]]:
    """(key, value before, value after) of each setting of a resumed run's config
    (``section.key``) that differs from its checkpoint's, the keys of
    :data:`FREE_ON_RESUME` left out; paths are compared resolved."""
    if before is None:
        return []
    flat_before, flat_after = _flat(before), _flat(after)
    out = []
    for key in sorted(set(flat_before) | set(flat_after)):
        old, new = flat_before.get(key), flat_after.get(key)
        if key in FREE_ON_RESUME or _same(key, old, new):
            continue
        out.append((key, old, new))
    return out


def _flat(conf: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in conf.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return out


def _same(key: str, old: Any, new: Any) -> bool:
    if key in _PATHS and old and new:
        return Path(old).resolve() == Path(new).resolve()
    return old == new


def check_out(cfg: TrainConfig, out_dir: Path) -> None:
    """Refuse an ``out_dir`` that the run's checkpoints and logs would mix into
    another run of this project (a reconstruction, an export, an evaluation:
    `sfm/images.run_folder_kind`) or into the data it trains on (a folder of
    `data_folders`, or one inside it). Writes nothing.

    Raises:
        DataError: one of these.
    """
    from ..sfm.images import run_folder_kind

    kind = run_folder_kind(out_dir, lock=False)
    if kind:
        raise DataError(
            f"--out {out_dir} is the output folder of an oamatcher-sfm {kind}: the "
            "training run's checkpoints and logs would be mixed into it; choose "
            "another --out"
        )
    where = out_dir.resolve()
    for flag, folder in data_folders(cfg):
        if where == folder.resolve() or folder.resolve() in where.parents:
            place = "is" if where == folder.resolve() else "lies inside"
            raise DataError(
                f"--out {out_dir} {place} {flag} {folder}: the training run's "
                "checkpoints and logs would be mixed into the data it trains on; "
                f"choose an --out outside {folder}"
            )


def data_folders(cfg: TrainConfig) -> list[tuple[str, Path]]:
    """``(flag, folder)`` of each place the run's data kinds read."""
    d = cfg.data
    kinds = set(d.kind.split("+"))
    named = []
    if kinds & {"homography", "megadepth"} or (kinds & {"colmap"} and not d.scenes):
        named.append(("--data", d.root))
    if "colmap" in kinds and d.scenes:
        named.append(("--scenes", d.scenes))
    if "megadepth" in kinds and d.scene_info:
        named.append(("--scene-info", d.scene_info))
    return [(flag, Path(path)) for flag, path in named if path]


@contextmanager
def run_folder(out_dir: Path) -> Iterator[None]:
    """Exclusive use of ``out_dir`` by this run: two runs into one folder would
    overwrite each other's checkpoints. Rank 0 holds the lock for all ranks."""
    from ..sfm.output import OutputLock

    with OutputLock(out_dir, flag="--out") as lock:
        if lock.taken_over:
            LOG.warning(lock.taken_over)
        yield


@dataclass(frozen=True)
class TrainJob:
    """Where ``oamatcher-sfm train`` writes and how it runs: the run folder, the
    weights it starts from, the device, the torch CPU threads (None: torch's) and
    what the process does with freed memory (``release``: glibc's default, gives
    large blocks back to the kernel; ``retain``: keeps them for the next step,
    faster when every step has the same size, the resident memory staying at its
    peak and growing when sizes vary)."""

    out: Path = Path("runs/train")
    init: Path | None = None
    device: str = "auto"
    threads: int | None = None
    memory: str = "release"


def main(cfg: TrainConfig, job: TrainJob) -> int:
    """Train (or resume) by ``cfg`` into ``job.out``; say where the model is."""
    if job.threads:
        torch.set_num_threads(job.threads)
    if job.memory == "retain":
        retain_freed_memory()
    try:
        path = train(cfg, job.out, job.init, job.device)
    except QuietExit as stop:  # rank 0 (or the rank that failed) says why
        return stop.status
    if reporting():
        print(f"model checkpoint: {path}")
    return 0


def make_validation(cfg: TrainConfig, items: list[dict], device: torch.device):
    """``validate(model, dtype) -> dict`` of the trainer: corner accuracy on
    homography pairs, pose AUC on pairs with depth and poses."""
    from .validation import validate_homography, validate_pose

    vfn = validate_homography if cfg.data.kind == "homography" else validate_pose
    return functools.partial(_run_validation, vfn, items, device)


def _run_validation(vfn, items, device, model, dtype) -> dict:
    return vfn(model, items, device, dtype)
