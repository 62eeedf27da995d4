"""The training loop: one step, resumable checkpoints, validation, logs, DDP.

``out_dir`` holds ``last.pt`` (everything needed to resume: model, optimiser,
schedule, step, config, and the number of processes it ran on), ``model.pt``
(the model alone, fp32, written by
:func:`oamatcher_sfm.model.checkpoint.save_checkpoint`: what the Matcher loads),
``losses.jsonl`` (one line per ``log_every`` steps: averaged losses, lr, speed)
and ``val.jsonl`` (one line per validation). Ctrl-C (SIGINT) or SIGTERM ends the
run after the step in progress, with the checkpoint written as at the deadline;
a second one aborts at once. Under torchrun what rank 0 alone writes (the logs,
the checkpoints) is `agreed`: a full disk there stops every rank with its sentence.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from ..errors import CheckpointError, DataError
from ..io.lists import append_text, write_text
from ..model.checkpoint import save_checkpoint, save_whole
from .config import TrainConfig
from .distributed import DistContext, QuietExit, agreed, single_process
from .groundtruth import coarse_gt
from .losses import total_loss
from .mlws import label_weights
from .optim import (
    PrecisionModel,
    build_optimizer,
    channels_last,
    lr_factor,
    resolve_precision,
)
from .sampling import StepBatchSampler, collate, to_device

LOG = logging.getLogger(__name__)
FORMAT = "oamatcher-sfm-train/1"
LOGS = ("losses.jsonl", "val.jsonl")


@contextmanager
def stop_requests() -> Iterator[dict[str, bool]]:
    """While open, SIGINT and SIGTERM set ``flag["stop"]`` instead of killing
    the process (a second signal raises KeyboardInterrupt at once). Outside the
    main thread, where handlers cannot be set, the flag never turns True."""
    flag = {"stop": False}

    def handler(signum, frame):
        if flag["stop"]:
            raise KeyboardInterrupt
        flag["stop"] = True
        LOG.warning(
            "%s: stopping after this step and saving (again to abort at once)",
            signal.Signals(signum).name,
        )

    try:
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread
        yield flag
        return
    try:
        yield flag
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)


def _data_worker_ignores_stop_signals(worker_id: int) -> None:
    """A data worker leaves SIGINT and SIGTERM to the training process, which
    finishes its step, saves and then shuts the workers down. A scheduler (SLURM)
    and a terminal signal the whole process group, and PyTorch's workers die of a
    SIGTERM not sent by their parent, which would end the run without saving."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


@contextmanager
def data_batches(loader: torch.utils.data.DataLoader) -> Iterator[Iterator]:
    """``iter(loader)``, whose worker processes are told to stop and joined on
    every way out of the block: an error or a second Ctrl-C too, where Python's
    exit handler would otherwise terminate() them with the SIGTERM they ignore
    and wait for them."""
    batches = iter(loader)
    try:
        yield batches
    finally:
        shutdown = getattr(batches, "_shutdown_workers", None)  # no public API
        if shutdown is not None:
            shutdown()


def deadline_from(until: str, max_minutes: float, now: float | None = None) -> float:
    """Unix time at which to stop: the earlier of ``until`` ("HH:MM" UTC, today;
    tomorrow if that time has passed) and now + ``max_minutes``; inf if neither."""
    now = time.time() if now is None else now
    out = math.inf
    if max_minutes > 0:
        out = now + 60.0 * max_minutes
    if until:
        hh, mm = (int(x) for x in until.split(":"))
        t = datetime.fromtimestamp(now, timezone.utc).replace(
            hour=hh, minute=mm, second=0, microsecond=0
        )
        if t.timestamp() <= now:
            t += timedelta(days=1)
        out = min(out, t.timestamp())
    return out


@dataclass(frozen=True)
class TrainData:
    """What a run trains on: the training pairs, and ``validate(compute_model,
    dtype) -> dict`` of floats, called on rank 0 (None: no validation)."""

    dataset: Any
    validate: Callable[[nn.Module, torch.dtype], dict] | None = None


class Trainer:
    """Trains ``model`` (the fp32 master) on ``data`` with ``cfg`` into ``out_dir``.

    ``ctx`` places the process (default: a plain run on the CPU); with a world
    larger than 1 the process group must be initialised (see
    :mod:`oamatcher_sfm.train.distributed`).
    """

    def __init__(
        self,
        model: nn.Module,
        cfg: TrainConfig,
        out_dir: str | Path,
        data: TrainData,
        ctx: DistContext | None = None,
    ):
        ctx = ctx or single_process()
        self.cfg = cfg
        self.device = ctx.device
        self.out_dir = Path(out_dir)
        self.dataset = data.dataset
        self.validate_fn = data.validate
        self.ctx, self.rank, self.world = ctx, ctx.rank, ctx.world
        model = model.to(self.device)
        precision = resolve_precision(cfg.trainer.precision, self.device)
        if channels_last(cfg.trainer.channels_last, precision):
            model = model.to(memory_format=torch.channels_last)
        self.pm = PrecisionModel(model, precision)
        self.pm.master.train()
        self.pm.compute.train()
        self.opt, self.sched = build_optimizer(self.pm.master, cfg.optim)
        self.step = 0
        self.resumed_config: dict | None = None  # train_config of a loaded last.pt
        self.resumed_world: int | None = None  # its processes (None: not saved)
        self.interrupted = False  # the last fit() ended on SIGINT / SIGTERM
        self.runner: nn.Module = self.pm.compute
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.runner = nn.parallel.DistributedDataParallel(
                self.pm.compute, device_ids=ids, find_unused_parameters=True
            )

    # ---- one step ------------------------------------------------------------------

    def train_step(self, batch: dict) -> dict[str, float]:
        """Forward, the four losses, backward, clip, AdamW and schedule step."""
        cfg = self.cfg
        batch = to_device(batch, self.device)
        gt = coarse_gt(batch, cfg.loss.depth_rel_thr)
        lw = label_weights(gt, cfg.loss.kappa)
        dtype = self.pm.input_dtype()
        data = {
            "image0": batch["image0"].to(dtype),
            "image1": batch["image1"].to(dtype),
            "gt_b_ids": gt.b_ids,
            "gt_i_ids": gt.i_ids,
            "gt_j_ids": gt.j_ids,
        }
        for key in ("mask0", "mask1"):
            if key in batch:
                data[key] = batch[key]
        with self.pm.autocast(self.device):
            out = self.runner(data)
        terms = total_loss(batch, out, gt, lw, cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        self.pm.grads_to_master()
        norm = nn.utils.clip_grad_norm_(
            self.pm.master.parameters(), cfg.optim.grad_clip
        )
        finite = bool(torch.isfinite(terms["loss"])) and bool(torch.isfinite(norm))
        if finite:  # a non-finite step is skipped, not applied
            self.opt.step()
        self.sched.step()
        self.pm.master_to_compute()
        self.step += 1
        logs = {k: float(v.detach()) for k, v in terms.items()}
        logs.update(grad_norm=float(norm), lr=self.sched.get_last_lr()[0])
        logs["skipped"] = float(not finite)
        logs["matches"] = float(out["b_ids"].numel())
        return logs

    # ---- checkpoints ---------------------------------------------------------------

    def state(self) -> dict:
        """Everything needed to resume, as a picklable dict."""
        return {
            "format": FORMAT,
            "step": self.step,
            "model": model_payload(self.pm.master),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "train_config": self.cfg.to_dict(),
            "torch_rng": torch.get_rng_state(),
            "world": self.world,
        }

    def save(self, path: str | Path | None = None) -> Path:
        """Write ``last.pt`` and ``model.pt`` atomically (rank 0 only)."""
        path = Path(path) if path else self.out_dir / "last.pt"
        if self.rank != 0:
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        save_whole(self.state(), path)
        extra = {"step": self.step, "train_config": json.dumps(self.cfg.to_dict())}
        save_checkpoint(path.parent / "model.pt", self.pm.master, extra=extra)
        return path

    def load(self, path: str | Path) -> None:
        """Resume from a ``last.pt`` written by :meth:`save`."""
        path = Path(path)
        try:
            st = torch.load(path, map_location=self.device, weights_only=False)
        except Exception as err:  # zip/pickle errors differ by torch version
            raise CheckpointError(_unreadable(path, err)) from err
        self.load_state(st, path)

    def load_state(self, st: dict, path: Path, resume: bool = True) -> None:
        """Load a :meth:`state` dict read from ``path``: everything (``resume``), or
        only the weights and the optimiser's moments (a new schedule from step 0)."""
        if not isinstance(st, dict) or st.get("format") != FORMAT:
            raise CheckpointError(
                f"{path} is not a training checkpoint of this trainer (format "
                f"{st.get('format') if isinstance(st, dict) else None!r})."
            )
        load_model_payload(self.pm.master, st["model"], path)
        if resume:
            self.opt.load_state_dict(st["optimizer"])
            self.sched.load_state_dict(st["scheduler"])
            self.step = int(st["step"])
            torch.set_rng_state(st["torch_rng"])
            self.resumed_config = st.get("train_config")
            self.resumed_world = st.get("world")
            self._apply_optim_config()
        else:  # keep this schedule's learning rates, carry the moments
            groups = self.opt.state_dict()["param_groups"]
            self.opt.load_state_dict(
                {"state": st["optimizer"]["state"], "param_groups": groups}
            )
        self.pm.buffers_to_compute()

    def _apply_optim_config(self) -> None:
        """The learning rate, weight decay and betas of this run's config over
        those the loaded optimiser and schedule restored, as the warm-up and decay
        (read from the config at each step) already are: a run resumed with
        another ``--lr`` goes on with it."""
        oc = self.cfg.optim
        self.sched.base_lrs = [oc.lr for _ in self.opt.param_groups]
        for group in self.opt.param_groups:
            group.update(initial_lr=oc.lr, weight_decay=oc.weight_decay)
            group.update(betas=oc.betas, lr=oc.lr * lr_factor(self.step, oc))
        self.sched._last_lr = [g["lr"] for g in self.opt.param_groups]

    # ---- the loop ------------------------------------------------------------------

    def fit(self, max_steps: int | None = None) -> int:
        """Train until ``max_steps`` (default: config) or the deadline; returns the
        final step. Saves a checkpoint every ``checkpoint_every_s`` and at the end."""
        tc = self.cfg.trainer
        max_steps = tc.max_steps if max_steps is None else max_steps
        deadline = deadline_from(tc.until, tc.max_minutes)
        loader = torch.utils.data.DataLoader(
            self.dataset,
            batch_sampler=StepBatchSampler(
                self.step, tc.batch_size, self.rank, self.world
            ),
            collate_fn=collate,
            num_workers=self.cfg.data.num_workers,
            worker_init_fn=_data_worker_ignores_stop_signals,
        )
        main = self.rank == 0
        if main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        bar = tqdm(
            initial=self.step, total=max_steps, disable=not main, mininterval=30.0
        )
        acc: dict[str, float] = {}
        n_acc, t_acc, last_ckpt = 0, time.time(), time.time()
        # a rerun of a finished run does not validate its last step again
        validated = _last_step(self.out_dir / "val.jsonl") if main else -1
        with stop_requests() as request, data_batches(loader) as data_iter:
            while self.step < max_steps and not self._stop(deadline, request):
                logs = self.train_step(self._next_batch(data_iter))
                for k, v in logs.items():
                    acc[k] = acc.get(k, 0.0) + v
                n_acc += 1
                bar.update(1)
                if self.step % tc.log_every == 0:
                    seconds = (time.time() - t_acc) / n_acc
                    log = functools.partial(self._log, acc, n_acc, seconds, bar)
                    agreed(self.ctx, log)
                    acc, n_acc, t_acc = {}, 0, time.time()
                if tc.validate_every and self.step % tc.validate_every == 0:
                    agreed(self.ctx, self._validate)
                    validated = self.step
                if self._rank0s(time.time() - last_ckpt > tc.checkpoint_every_s):
                    agreed(self.ctx, self.save)
                    last_ckpt = time.time()
            self.interrupted = request["stop"]
        bar.close()
        agreed(self.ctx, self.save)
        if self.interrupted and main:
            LOG.warning(
                "interrupted at step %d; saved to %s: run the same command to resume",
                self.step,
                self.out_dir,
            )
        elif tc.validate_every and validated != self.step:
            agreed(self.ctx, self._validate)
        return self.step

    def _log(self, acc: dict, n_acc: int, s_per_step: float, bar: tqdm) -> None:
        """A line of ``losses.jsonl``: the means of ``acc`` over ``n_acc`` steps
        (rank 0 only)."""
        if self.rank != 0:
            return
        line = {k: v / n_acc for k, v in acc.items()}
        line.update(step=self.step, s_per_step=s_per_step)
        line["time"] = datetime.now(timezone.utc).strftime("%H:%M:%S")
        _append_jsonl(self.out_dir / "losses.jsonl", line)
        bar.set_postfix(loss=f"{line['loss']:.3f}", refresh=False)

    def _next_batch(self, data_iter: Iterator) -> dict:
        """The next batch; an error reading it (an image unreadable since the run
        began) ends the run with the checkpoint of the last step written, which
        the rerun after the fix resumes, instead of the steps since the last one
        being lost. Under torchrun the ranks agree on it (`agreed`): one whose
        batch failed left the others waiting in the step's collectives until
        torchrun ended them, with nothing saved."""
        try:
            return agreed(self.ctx, lambda: next(data_iter))
        except QuietExit:  # another rank's batch failed: it says why
            self._save_together()
            raise
        except Exception as err:
            self._save_together()
            sentence = worker_error(err)
            if sentence is None:
                raise
            raise DataError(
                f"{sentence}; {self.out_dir / 'last.pt'} holds step {self.step}: "
                "mend the data and rerun the same command to resume"
            ) from err

    def _save_together(self) -> None:
        """`save` (rank 0 writes), the other ranks waiting for it: torchrun ends
        every rank once one has left, rank 0 too while it writes."""
        agreed(self.ctx, self.save)

    def _validate(self) -> dict | None:
        if self.rank != 0 or self.validate_fn is None:
            return None
        t = time.time()
        res = self.validate_fn(self.pm.compute, self.pm.input_dtype())
        res.update(step=self.step, seconds=time.time() - t)
        _append_jsonl(self.out_dir / "val.jsonl", res)
        LOG.info("validation at step %d: %s", self.step, res)
        return res

    def _stop(self, deadline: float, request: dict[str, bool]) -> bool:
        """Past the deadline or asked to stop (decided on rank 0 and shared, so
        ranks stop together)."""
        return self._rank0s(time.time() >= deadline or request["stop"])

    def _rank0s(self, value: bool) -> bool:
        """``value`` as rank 0 has it, on every rank: what the ranks do together
        (stop, save) is decided once."""
        if self.world == 1:
            return value
        flag = torch.tensor([float(value)], device=self.device)
        torch.distributed.broadcast(flag, 0)
        return bool(flag.item())


def _unreadable(path: Path, err: Exception) -> str:
    """Why a run's ``last.pt`` cannot be resumed, and what to do: with a
    ``model.pt`` beside it, deleting it alone would leave a folder that a new run
    refuses to train into (it would replace that model)."""
    what = (
        f"cannot read training checkpoint {path}: truncated, corrupt or not a "
        f"torch file ({type(err).__name__})"
    )
    model = path.parent / "model.pt"
    if model.is_file():
        return (
            f"{what}; copy it again, or start a new run with another --out "
            f"(--init {model} starts it from the weights saved last)."
        )
    return f"{what}; copy it again, or delete it to start afresh."


def model_payload(model: nn.Module) -> dict:
    """The model alone: its architecture config and an fp32 state dict."""
    sd = {
        k: v.detach().float().cpu().contiguous() if v.is_floating_point() else v.cpu()
        for k, v in model.state_dict().items()
    }
    return {
        "format": "oamatcher-sfm-model/1",
        "config": model.conf.to_dict(),
        "state_dict": sd,
    }


def load_model_payload(model: nn.Module, payload: dict, path: Path) -> None:
    """Load :func:`model_payload` output, checking the architecture config (the
    training-only cap ``matching.max_matches_train`` may differ)."""
    if _arch(payload.get("config")) != _arch(model.conf.to_dict()):
        raise CheckpointError(_other_network(path, payload.get("config"), True))
    model.load_state_dict(payload["state_dict"])


def _other_network(path: Path, conf: dict | None, resume: bool) -> str:
    """The sentence for a checkpoint of another network than the run's, naming
    the ``--model-preset`` it is of when it is one; ``resume``: the run's own
    ``last.pt``, else an ``--init``."""
    name = _preset_of(conf)
    if name and resume:
        return (
            f"{path} was trained with --model-preset {name}, another network than "
            f"this run's; rerun with --model-preset {name} to resume it, or choose "
            "another --out for a new run."
        )
    if name:
        return (
            f"{path} holds the --model-preset {name} network, not this run's; give "
            f"--model-preset {name} to start from it, or leave --init out to start "
            "from random weights."
        )
    if resume:
        return (
            f"{path} was trained with another architecture config; build the model "
            "with the checkpoint's config or start a fresh run directory."
        )
    return (
        f"{path} has another architecture than this run's network; pick the "
        "matching --model-preset or start from random weights."
    )


def _preset_of(conf: dict | None) -> str | None:
    """The network preset whose architecture ``conf`` is, or None."""
    from ..model.config import PRESETS

    for name, make in PRESETS.items():
        if _arch(make().to_dict()) == _arch(conf):
            return name
    return None


def worker_error(err: Exception) -> str | None:
    """The message of the error a data-loader worker raised, or None for an error
    of this process. PyTorch passes a worker's error on with the worker's
    traceback in its text, as a RuntimeError when it cannot rebuild the error's
    type: its last line is the error itself, `module.Type: message`."""
    text = str(err).rstrip()
    if "Original Traceback" not in text:
        return None
    return text.splitlines()[-1].split(": ", 1)[-1]


def load_init_weights(model: nn.Module, path: str | Path) -> str:
    """Start ``model`` from the weights of a model checkpoint (e.g. the shipped
    one, or a run's ``model.pt``) or of a run's ``last.pt``, trained with the
    same architecture (the training-only cap of refined matches may differ).
    Returns what it started from, for the log."""
    from ..model.checkpoint import load_checkpoint

    path = Path(path)
    state = _resume_state(path)
    if state is None:
        init, _ = load_checkpoint(path)
        conf, weights, what = init.conf.to_dict(), init.state_dict(), str(path)
    else:  # the weights only: a new run, its own schedule from step 0
        conf, weights = state["model"]["config"], state["model"]["state_dict"]
        what = (
            f"the weights of {path} at step {state['step']} (a new run from step 0; "
            f"to go on with that run instead, give --out {path.parent})"
        )
    if _arch(conf) != _arch(model.conf.to_dict()):
        raise CheckpointError(_other_network(path, conf, False))
    model.load_state_dict(weights)
    return what


def _resume_state(path: Path) -> dict | None:
    """The :meth:`Trainer.state` a ``last.pt`` holds; None for any other file."""
    try:
        st = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a file, or not torch's: load_checkpoint says which
        return None
    return st if isinstance(st, dict) and st.get("format") == FORMAT else None


def _arch(conf: dict | None) -> dict | None:
    """A config dict without the training-only entries."""
    if conf is None:
        return None
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in conf.items()}
    out.get("matching", {}).pop("max_matches_train", None)
    return out


def trim_logs(out_dir: Path, step: int) -> None:
    """Drop the lines of ``losses.jsonl`` and ``val.jsonl`` past ``step``, the
    step a run resumes from (or 0 for a fresh one), and a last line cut short: a
    run killed (``kill -9``, a crash) after its last checkpoint logged steps
    that the resumed run repeats. Each file is rewritten whole or not at all
    (`io/lists.write_text`: a full disk is `DiskFullError`)."""
    for name in LOGS:
        path = out_dir / name
        if not path.is_file():
            continue
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if not _past(line, step)]
        if len(kept) == len(lines):
            continue
        write_text(path, "".join(kept))
        LOG.warning(
            "%s: dropped %d line(s) past step %d, where this run starts",
            path,
            len(lines) - len(kept),
            step,
        )


def _past(line: str, step: int) -> bool:
    """Whether a log line is of a step past ``step``, or a last line cut short."""
    try:
        record = json.loads(line)
    except ValueError:
        return not line.endswith("\n")  # a line being written when killed
    return isinstance(record, dict) and record.get("step", 0) > step


def _last_step(path: Path) -> int:
    """The step of the last line of a log (-1: none)."""
    if not path.is_file():
        return -1
    for line in reversed(path.read_text().splitlines()):
        try:
            return int(json.loads(line).get("step", -1))
        except (ValueError, AttributeError):  # cut short, or not a record
            continue
    return -1


def _append_jsonl(path: Path, record: dict) -> None:
    """Append `record` as one line of `path` (`io/lists.append_text`).

    Raises:
        DiskFullError: the disk is full (the log is as it was).
    """
    append_text(path, json.dumps(json_record(record), allow_nan=False) + "\n")


def json_record(record: dict) -> dict:
    """``record`` as valid JSON holds it: a non-finite number (the loss of a
    step that was skipped for it) is null, and ``not_finite`` says what it was,
    e.g. ``{"loss": "nan"}`` (most JSON readers refuse NaN and Infinity)."""
    out, not_finite = {}, {}
    for key, value in record.items():
        if isinstance(value, float) and not math.isfinite(value):
            not_finite[key] = str(value)
            value = None
        out[key] = value
    if not_finite:
        out["not_finite"] = not_finite
    return out
