"""A training campaign: phases run one after another, resumable from ONE state file.

The state file holds everything a resume needs: the weights, AdamW's second
moment, the schedule, the phase and its step (the data position: datasets are
indexed by the step, see :mod:`.sampling`), the RNG, the validation history and the
CPU time spent. It is small enough to commit (4.5 MB for the small preset, against 31
MB for fp32 weights and bf16 moments): the weights are stored as their change since a
base checkpoint (the one the campaign started from, e.g. the shipped weights) in
int8 blocks, each scaled by its largest change, so the fp32 weights come back to
within about 1/254 of a block's largest change; the second moment is factored into row
and column sums (Adafactor's approximation); the first moment is dropped (a resume
rebuilds it within about ten steps, a gentle restart). It is rewritten in place
(atomically) at every trainer checkpoint and at the end, so a campaign stopped by
Ctrl-C or SIGTERM writes it after the step in progress (one killed outright loses
at most ``checkpoint_every_s``), and the file carries the campaign from one
machine or session to the next.

Shipping is a separate decision (:func:`should_ship`): a generation replaces the
package's weights only when it beats the shipped one on the dev benchmarks.
"""

from __future__ import annotations

import functools
import logging
import math
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError
from ..model.checkpoint import save_whole
from .config import DataConfig, OptimConfig, TrainConfig, TrainerConfig
from .distributed import DistContext, single_process
from .trainer import FORMAT as TRAINER_FORMAT
from .trainer import TrainData, Trainer, load_init_weights

LOG = logging.getLogger(__name__)
FORMAT = "oamatcher-sfm-campaign/2"
WIDE = {  # augmentations covering the homography sets' viewpoint and scale changes
    "data__rotation": 90.0,
    "data__scale": (0.25, 4.0),
    "data__perspective": 0.3,
}


@dataclass(frozen=True)
class Phase:
    """One stage of a campaign: ``steps`` optimiser steps of the base config with
    ``overrides`` (``TrainConfig.replace`` keys) applied."""

    name: str
    steps: int
    overrides: tuple[tuple[str, Any], ...] = ()

    def config(self, base: TrainConfig) -> TrainConfig:
        return base.replace(**dict(self.overrides))


def base_config() -> TrainConfig:
    """What every phase of the next generation shares: the small network, batch 1,
    the shipped generation's optimiser settings with a longer decay."""
    return TrainConfig(
        optim=OptimConfig(lr=5e-4, warmup_steps=100, decay_every=3000),
        data=DataConfig(val_pairs=16),
        trainer=TrainerConfig(validate_every=1000, checkpoint_every_s=600.0),
    )


def next_generation(scenes: str = "outputs/train_scenes") -> tuple[Phase, ...]:
    """The recipe of the next generation: the reconstructed real scenes beside
    homographies with the shipped generation's augmentations, at a learning rate
    that continues the shipped weights' decay rather than restarting it; then
    the wide augmentations and the synthetic depth scenes joined in; then a final
    phase at the resolution the Matcher uses (longer side 840). Real pairs come
    first: wide homographies and synthetic scenes alone, from the shipped weights,
    made every dev figure worse (EXPERIMENTS.md); that attempt also restarted the
    learning rate at 5e-4, so ``wide`` keeps the continued decay of ``scenes``.
    ``final-840`` warms up again (the input size changes) to half of that and
    halves it every 70 steps, so the generation ends annealed (1.25e-5) rather
    than at a constant rate. It is 300 steps: a step there costs about five
    times one of ``wide`` (28-41 s against 6 s on the 2-core development CPU, as
    the pixels of a homography pair grow 6.9 times from 240x320), so its first
    plan of 1,000 steps would have taken 8-11 hours there (about 20 CPU-hours),
    more than all the phases before it."""
    wide = tuple(WIDE.items())
    real = (("data__scenes", scenes), ("data__max_side", 480))
    cont = (("optim__lr", 2e-4), ("optim__decay_every", 1000))
    return (
        Phase("scenes", 3000, (("data__kind", "homography+colmap"), *real, *cont)),
        Phase(
            "wide",
            3000,
            (("data__kind", "homography+synthetic+colmap"), *real, *wide, *cont),
        ),
        Phase(
            "final-840",
            300,
            (
                ("data__kind", "homography+colmap"),
                ("data__scenes", scenes),
                ("data__height", 632),
                ("data__width", 840),
                ("data__max_side", 840),
                ("optim__lr", 1e-4),
                ("optim__warmup_steps", 30),
                ("optim__decay_every", 70),
                *wide,
            ),
        ),
    )


def anneal_generation(scenes: str = "outputs/train_scenes") -> tuple[Phase, ...]:
    """The third generation: the end of the second one's ``wide`` phase (its best
    candidate, short of the shipped weights only on Strecha AUC@5) annealed on the
    same data at the same 480 px, from the learning rate ``wide`` ended at (5e-5)
    halved every 150 steps to 6.25e-6; the second generation's own end, a phase at
    840 px, fitted the training scenes and lost on the dev sets (EXPERIMENTS.md).
    Another seed than ``wide``'s, so the phase does not replay ``wide``'s first
    pairs."""
    wide = next_generation(scenes)[1]  # later overrides win: wide's data, new rate
    anneal = (
        ("optim__lr", 5e-5),
        ("optim__warmup_steps", 20),
        ("optim__decay_every", 150),
        ("trainer__seed", 3),
    )
    return (Phase("anneal-480", 600, (*wide.overrides, *anneal)),)


GENERATIONS = {"second": next_generation, "third": anneal_generation}


# ---- the state file ------------------------------------------------------------------

BLOCK = 256  # weights per int8 block of their change since the base
Ref = tuple[str, dict[str, torch.Tensor]]  # a base checkpoint's digest and weights


def load_base(path: Path | None) -> Ref | None:
    """The weights a campaign's state is stored against: the digest and fp32
    state dict of the model checkpoint ``path`` (None: no base)."""
    if path is None:
        return None
    from ..model.checkpoint import load_checkpoint

    model, meta = load_checkpoint(path)
    return meta["sha256"], model.state_dict()


def _encode_weights(payload: dict, base: Ref | None) -> dict:
    """The model payload with each floating tensor stored as its change since the
    base in int8 blocks of :data:`BLOCK`, each scaled by its largest change (the
    error is about 1/254 of that at most: far below the noise of a step); without a
    base, or for a tensor the base lacks, as it is (fp32)."""
    digest, ref = base if base is not None else (None, {})
    out = {}
    for name, t in payload["state_dict"].items():
        b = ref.get(name)
        if b is None or not t.is_floating_point() or b.shape != t.shape:
            out[name] = t
            continue
        d = (t.float() - b.float()).reshape(-1)
        d = torch.nn.functional.pad(d, (0, -d.numel() % BLOCK)).view(-1, BLOCK)
        scale = d.abs().amax(1).clamp_min(1e-30) / 127
        out[name] = {
            "q": torch.round(d / scale[:, None]).to(torch.int8),
            "scale": scale,
        }
    return {**payload, "state_dict": out, "base": digest}


def _decode_weights(payload: dict, base: Ref | None, path: Path) -> dict:
    digest = payload.get("base")
    if digest is not None and (base is None or base[0] != digest):
        raise CheckpointError(
            f"{path} stores its weights as changes to the model checkpoint of "
            f"digest {digest[:12]}, and "
            + (
                f"the base given has digest {base[0][:12]}"
                if base
                else "no base checkpoint was given"
            )
            + ": pass that checkpoint (--init; the shipped weights of the commit "
            "that wrote the state, see git log) or move the state aside."
        )
    sd = {}
    for name, t in payload["state_dict"].items():
        if isinstance(t, dict):
            b = base[1][name]
            d = (t["q"].float() * t["scale"][:, None]).reshape(-1)[: b.numel()]
            t = b.float() + d.view(b.shape)
        sd[name] = t
    out = {k: v for k, v in payload.items() if k != "base"}
    return {**out, "state_dict": sd}


def _compact(optimizer_state: dict) -> dict:
    """AdamW's state without the first moment (it rebuilds within ~10 steps of a
    resume) and with the second factored into row and column sums (Adafactor's
    approximation) for tensors of two or more dimensions, else in bfloat16."""
    out = {"param_groups": optimizer_state["param_groups"], "state": {}}
    for k, st in optimizer_state["state"].items():
        kept = {n: v for n, v in st.items() if not n.startswith("exp_avg")}
        v = st["exp_avg_sq"].float()
        if v.dim() >= 2:
            m = v.reshape(v.shape[0], -1)
            kept["exp_avg_sq"] = {"rows": m.sum(1), "cols": m.sum(0), "shape": v.shape}
        else:
            kept["exp_avg_sq"] = v.to(torch.bfloat16)
        out["state"][k] = kept
    return out


def _expand(optimizer_state: dict) -> dict:
    out = {"param_groups": optimizer_state["param_groups"], "state": {}}
    for k, st in optimizer_state["state"].items():
        v = st["exp_avg_sq"]
        if isinstance(v, dict):
            rows, cols = v["rows"], v["cols"]
            v = (torch.outer(rows, cols) / rows.sum().clamp_min(1e-30)).view(v["shape"])
        v = v.float()
        out["state"][k] = {**st, "exp_avg": torch.zeros_like(v), "exp_avg_sq": v}
    return out


def write_state(path: Path, trainer_state: dict, info: dict, base: Ref | None) -> None:
    """Replace ``path`` atomically by the campaign state, its weights stored
    against ``base`` (:func:`load_base`)."""
    st = dict(trainer_state)
    st["model"] = _encode_weights(st["model"], base)
    st["optimizer"] = _compact(st["optimizer"])
    payload = {"format": FORMAT, "trainer": st, **info}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_whole(payload, path)


def state_info(st: dict) -> dict:
    """The campaign info of a state read by :func:`read_state` (all but the trainer)."""
    return {k: v for k, v in st.items() if k not in ("format", "trainer")}


def read_state(path: Path, base: Ref | None = None) -> dict:
    """The campaign state of ``path``: fp32 weights (decoded against ``base``,
    the one it was written with), AdamW's moments expanded."""
    try:
        st = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        raise CheckpointError(
            f"cannot read campaign state {path} ({err}); restore it from git or "
            "delete it to start the campaign afresh."
        ) from err
    if not isinstance(st, dict) or st.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a campaign state ({FORMAT}).")
    if st["trainer"].get("format") != TRAINER_FORMAT:
        raise CheckpointError(f"{path} holds a trainer state of another format.")
    st["trainer"]["model"] = _decode_weights(st["trainer"]["model"], base, path)
    st["trainer"]["optimizer"] = _expand(st["trainer"]["optimizer"])
    return st


class CampaignTrainer(Trainer):
    """A Trainer whose every checkpoint also rewrites the campaign state file;
    ``info`` carries the phase, CPU hours and validation history."""

    def __init__(self, *args, state_path: Path, info: dict, ref: Ref | None, **kwargs):
        super().__init__(*args, **kwargs)
        self.state_path, self.ref = Path(state_path), ref
        self.info = dict(info, history=list(info["history"]))
        self._cpu0, self._hours0 = time.process_time(), info["cpu_hours"]

    def _validate(self) -> dict | None:
        res = super()._validate()
        if res is not None:
            self.info["history"].append({**res, "phase": self.info["phase_name"]})
        return res

    def current_info(self, **changes: Any) -> dict:
        hours = self._hours0 + (time.process_time() - self._cpu0) / 3600
        return {**self.info, "cpu_hours": hours, **changes}

    def save(self, path: str | Path | None = None) -> Path:
        out = super().save(path)
        if self.rank == 0:
            write_state(self.state_path, self.state(), self.current_info(), self.ref)
        return out


# ---- running ---------------------------------------------------------------------


def fresh_info(phases: tuple[Phase, ...]) -> dict:
    """The info of a campaign that has not started."""
    return {
        "phase": 0,
        "phase_name": phases[0].name,
        "carry": False,  # True: the trainer state ends the previous phase
        "cpu_hours": 0.0,
        "history": [],
        "schedule": [(p.name, p.steps) for p in phases],
    }


@dataclass(frozen=True)
class Campaign:
    """The phases to run, the state file the campaign resumes from, the folder
    (git-ignored) that receives each phase's logs and ``model.pt``, the base config
    (None: :func:`base_config`), the weights its state file is stored against
    (``init``: in the repository, so a fresh checkout can read the state) and the
    weights a new campaign starts from (``start``; None: ``init``)."""

    phases: tuple[Phase, ...]
    state_path: Path
    runs: Path
    base: TrainConfig | None = None
    init: Path | None = None
    start: Path | None = None

    @functools.cached_property
    def ref(self) -> Ref | None:
        """:func:`load_base` of ``init``, read once."""
        return load_base(self.init)


def run_campaign(
    campaign: Campaign,
    max_minutes: float = 0.0,
    device: str = "auto",
    phase_end: bool = False,
) -> dict:
    """Run (or resume from its state file) the campaign's phases until they are
    done or ``max_minutes`` have passed, or with ``phase_end`` until the current
    phase ends (its weights are then the state's, to evaluate before the next
    phase moves them); returns the state's info."""
    from .distributed import setup

    phases, state_path = campaign.phases, campaign.state_path
    base = campaign.base or base_config()
    deadline = time.time() + 60 * max_minutes if max_minutes > 0 else math.inf
    st = read_state(state_path, campaign.ref) if state_path.is_file() else None
    info = state_info(st) if st else fresh_info(phases)
    _check_schedule(state_path, info, phases)
    if st is not None and campaign.start is not None:
        LOG.warning(
            "%s resumes its campaign: %s is not used", state_path, campaign.start
        )
    ctx = single_process(setup(device).device)
    while info["phase"] < len(phases) and time.time() < deadline:
        phase = phases[info["phase"]]
        # max_minutes 0 means "no limit": a finite deadline keeps a positive one
        left = (
            max((deadline - time.time()) / 60, 1e-3) if math.isfinite(deadline) else 0.0
        )
        cfg = phase.config(base).replace(trainer__max_minutes=left)
        trainer = _phase_trainer(campaign, phase, cfg, ctx, info)
        if st is not None:
            trainer.load_state(st["trainer"], state_path, resume=not info["carry"])
        elif (campaign.start or campaign.init) is not None:
            _load_init(trainer, campaign.start or campaign.init)
        LOG.info("campaign phase %s from step %d", phase.name, trainer.step)
        trainer.fit(max_steps=phase.steps)
        done = trainer.step >= phase.steps
        next_phase = {"phase": info["phase"] + 1, "carry": True} if done else {}
        info = trainer.current_info(**next_phase)  # with the last validation
        st = {"trainer": trainer.state()}
        write_state(state_path, st["trainer"], info, campaign.ref)
        if trainer.interrupted:  # SIGINT / SIGTERM: saved, the caller says so
            raise KeyboardInterrupt
        if not done or phase_end:  # the deadline, or the phase evaluated first
            return info
    return info


def _check_schedule(path: Path, info: dict, phases: tuple[Phase, ...]) -> None:
    """A state file resumes a schedule whose phases up to the current one are
    those it was written for (later phases may be changed or added, and so may
    the current one while it has not started: ``carry``); ``info`` then records
    this schedule."""
    theirs = [[name, steps] for name, steps in info["schedule"]]
    ours = [[p.name, p.steps] for p in phases]
    n = min(info["phase"] + (0 if info["carry"] else 1), len(theirs))
    if ours[:n] != theirs[:n]:
        raise CheckpointError(
            f"{path} holds a campaign of another schedule (phases {theirs[:n]} so "
            f"far, this one has {ours[:n]}); move that file aside to start this "
            "campaign afresh."
        )
    info["schedule"] = [tuple(x) for x in ours]


def _phase_trainer(
    campaign: Campaign, phase: Phase, cfg: TrainConfig, ctx: DistContext, info: dict
) -> CampaignTrainer:
    """The trainer of one phase: a fresh model (seeded) on the phase's data."""
    from ..model.oamatcher import OAMatcher
    from .run import build_datasets, build_model_config, make_validation

    torch.manual_seed(cfg.trainer.seed)
    model = OAMatcher(build_model_config(cfg))
    dataset, val_items = build_datasets(cfg)
    data = TrainData(dataset, make_validation(cfg, val_items, ctx.device))
    return CampaignTrainer(
        model,
        cfg,
        campaign.runs / phase.name,
        data,
        ctx,
        state_path=campaign.state_path,
        info={**info, "phase_name": phase.name, "carry": False},
        ref=campaign.ref,
    )


def _load_init(trainer: Trainer, init: Path) -> None:
    load_init_weights(trainer.pm.master, init)
    trainer.pm.buffers_to_compute()
    LOG.info("campaign initialised from %s", init)


# ---- shipping --------------------------------------------------------------------

SHIP_METRICS = (  # dev benchmark figures, higher is better
    "homography_corner<3px",
    "strecha_auc@5",
    "scannet_auc@20",
)


LOSS_SE = 1.0  # a ship figure may be lower by at most this many standard errors
GAIN_SE = 2.0  # and one must be higher by more than this many


def should_ship(spread: dict[str, dict[str, float]]) -> bool:
    """A generation ships only when it beats the shipped one on the dev benchmarks:
    no figure of :data:`SHIP_METRICS` lower by more than ``LOSS_SE`` standard
    errors and one higher by more than ``GAIN_SE``. ``spread``: each figure's
    ``difference`` (candidate - shipped) and paired-bootstrap ``standard_error``
    over the same pairs (``pipelines/train_campaign.py: spread``). The dev sets are
    small (15-69 pairs), so a rule of "no figure lower at all" is decided by noise
    (a saturated Strecha AUC@5 moves by tenths of a point between equal models)."""
    missing = [m for m in SHIP_METRICS if m not in spread]
    if missing:
        raise KeyError(f"dev figures missing: {missing}")
    d = [spread[m]["difference"] for m in SHIP_METRICS]
    se = [spread[m]["standard_error"] for m in SHIP_METRICS]
    no_loss = all(x >= -LOSS_SE * e for x, e in zip(d, se, strict=True))
    return no_loss and any(x > GAIN_SE * e for x, e in zip(d, se, strict=True))
