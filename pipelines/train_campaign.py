"""The next generation's training campaign: resumes from its one state file.

    nice -n 19 python pipelines/train_campaign.py --threads 1 --until 12:00 \\
        > runs/campaign/train.log 2>&1 &
    python pipelines/train_campaign.py --status          # phase, step, validation
    python pipelines/train_campaign.py --ship             # evaluate, ship if better
    python pipelines/train_campaign.py --phase-end ...    # stop when a phase ends

The schedule is one of :data:`oamatcher_sfm.train.campaign.GENERATIONS`
(``--generation``): ``second`` (the reconstructed ``train_scenes`` beside
homographies, then the wide augmentations and synthetic depth joined in, then a
final phase at 840 px; ended) or ``third`` (the default: the end of the second's
``wide`` phase, ``--start``, annealed at 480 px);
``pipelines/train_scenes.py --reconstruct-only`` makes the scenes first. Every run
continues where the state file
``pipelines/train_campaign_state.pt`` stopped (weights, optimiser, schedule, phase,
step = data position); it is rewritten in place at every checkpoint and is
committed, so the next session (a fresh checkout) carries the campaign on. It stays
small (4.5 MB with the small preset) by storing the weights as their change since the
shipped weights (``--init``) in int8 blocks and AdamW's second moment factored, the
first dropped (:mod:`oamatcher_sfm.train.campaign`); shipping a generation rewrites it
against the new shipped weights. A new campaign starts from ``--start`` (default:
the shipped weights); its state is stored against ``--init`` all the same, so a
fresh checkout reads it without the start weights. One state file holds one
campaign: move an ended one aside to start the next.
The scenes are git-ignored outputs: on a fresh checkout, rerun
``pipelines/train_scenes.py --reconstruct-only`` before the ``scenes`` phase.

``--ship`` runs the dev benchmarks (``pipelines/eval_homography.py``,
``pipelines/eval_pose.py``) for the campaign's current weights and the shipped
ones, and replaces ``oamatcher_sfm/weights/`` (``pipelines/ship_checkpoint.py``)
only when :func:`~oamatcher_sfm.train.campaign.should_ship` says the campaign is
better; then add its row to ``MODEL_CARD.md``. The verdict is taken on each ship
figure's difference and paired-bootstrap standard error (``spread``, printed beside
it): the dev sets are small, and a difference inside that noise decides nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from pathlib import Path

import torch

from oamatcher_sfm.cli import broken_pipe
from oamatcher_sfm.errors import OAMatcherError
from oamatcher_sfm.eval.metrics import paired_bootstrap, pose_auc, proportions_under
from oamatcher_sfm.matcher import DEFAULT_WEIGHTS
from oamatcher_sfm.memory import retain_freed_memory
from oamatcher_sfm.model.checkpoint import load_checkpoint
from oamatcher_sfm.options import positive
from oamatcher_sfm.sfm.output import OutputLock
from oamatcher_sfm.train.arguments import (
    MEMORY_FLAG,
    add_device_argument,
    add_stop_arguments,
)
from oamatcher_sfm.train.campaign import (
    GENERATIONS,
    Campaign,
    load_base,
    read_state,
    run_campaign,
    should_ship,
    state_info,
    write_state,
)
from oamatcher_sfm.train.trainer import deadline_from

ROOT = Path(__file__).resolve().parents[1]
STATE = ROOT / "pipelines" / "train_campaign_state.pt"
RUNS = ROOT / "runs" / "campaign"


def status(state: Path, init: Path | None) -> dict:
    """The phase to run (or "done") and its step, the phase and step that wrote
    the weights (the end of the previous phase when it has not started), CPU
    hours and the last validation of the state file."""
    st = read_state(state, load_base(init))
    schedule, i, step = st["schedule"], st["phase"], st["trainer"]["step"]
    return {
        "phase": schedule[i][0] if i < len(schedule) else "done",
        "phase_index": i,
        "step": 0 if st["carry"] else step,
        "weights": {"phase": st["phase_name"], "step": step},
        "cpu_hours": round(st["cpu_hours"], 3),
        "schedule": st["schedule"],
        "last_validation": st["history"][-1] if st["history"] else None,
    }


def export_model(st: dict, dest: Path) -> Path:
    """The weights of a state read by ``read_state`` as a model checkpoint (what
    eval and shipping read)."""
    from oamatcher_sfm.model.checkpoint import save_checkpoint
    from oamatcher_sfm.model.config import OAMatcherConfig
    from oamatcher_sfm.model.oamatcher import OAMatcher

    payload = st["trainer"]["model"]
    model = OAMatcher(OAMatcherConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    extra = {"step": st["trainer"]["step"], "phase": st["phase_name"]}
    extra["cpu_hours"] = st["cpu_hours"]
    return save_checkpoint(dest, model, extra=extra)


def eval_run_name(weights: str | None) -> str:
    """The folder the dev benchmarks write ``weights``' results into."""
    sys.path.insert(0, str(ROOT / "pipelines"))
    import eval_pose

    return eval_pose.run_name("oamatcher", weights)


def dev_figures(weights: str | None, output: Path) -> dict[str, float]:
    """The dev figures of :data:`SHIP_METRICS` for ``weights`` (None: shipped)."""
    sys.path.insert(0, str(ROOT / "pipelines"))
    import eval_homography
    import eval_pose

    if eval_homography.run(output, ["oamatcher"], weights, "auto", True) != 0:
        raise SystemExit("eval_homography failed")
    if eval_pose.run(output, ["oamatcher"], weights, "auto", True) != 0:
        raise SystemExit("eval_pose failed")
    name = eval_run_name(weights)

    def summary(*parts: str) -> dict:
        return json.loads((output.joinpath(*parts) / name / "summary.json").read_text())

    return {
        "homography_corner<3px": summary("homography")["corner<3px"],
        "strecha_auc@5": summary("strecha")["auc@5"],
        "scannet_auc@20": summary("scannet_sample")["auc@20"],
    }


PAIR_ERRORS = {  # each ship metric: its benchmark folder, per-pair error, statistic
    "homography_corner<3px": (
        "homography",
        "corner_err",
        lambda e: proportions_under(e, [3])[0],
    ),
    "strecha_auc@5": ("strecha", "pose_err", lambda e: pose_auc(e, [5])[0]),
    "scannet_auc@20": ("scannet_sample", "pose_err", lambda e: pose_auc(e, [20])[0]),
}


def pair_errors(csv_path: Path, column: str) -> dict[tuple[str, ...], float]:
    """One error per pair (keyed by its first three columns: sequence or scene
    and the two images) from an eval's ``pairs.csv``; failures are inf."""
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    at = rows[0].index(column)
    return {tuple(r[:3]): float(r[at] or "inf") for r in rows[1:]}


def spread(output: Path, new: str, old: str) -> dict[str, dict[str, float]]:
    """For each ship metric, the candidate's difference from the shipped weights
    over the same pairs and its paired-bootstrap standard error (the dev sets are
    small: a difference within a standard error or two is noise): what
    :func:`should_ship` decides on."""
    out = {}
    for metric, (folder, column, statistic) in PAIR_ERRORS.items():
        a, b = (
            pair_errors(output / folder / n / "pairs.csv", column) for n in (new, old)
        )
        if a.keys() != b.keys():
            raise SystemExit(f"{output / folder}: {new} and {old} have other pairs")
        keys = sorted(a)
        diff, se = paired_bootstrap(
            [a[k] for k in keys], [b[k] for k in keys], statistic
        )
        out[metric] = {"difference": diff, "standard_error": se}
    return out


def ship(state: Path, output: Path, init: Path) -> int:
    """Evaluate the campaign's weights beside the shipped ones; ship them if
    better, and then store the state against the new shipped weights."""
    st = read_state(state, load_base(init))
    candidate = export_model(st, RUNS / "candidate" / "model.pt")
    new = dev_figures(str(candidate), output)
    old = dev_figures(None, output)
    names = [eval_run_name(w) for w in (str(candidate), None)]
    report = {"candidate": new, "shipped": old, "spread": spread(output, *names)}
    verdict = should_ship(report["spread"])
    print(json.dumps({**report, "ship": verdict}, indent=1))
    if not verdict:
        return 0
    sys.path.insert(0, str(ROOT / "pipelines"))
    import ship_checkpoint

    rc = ship_checkpoint.main(
        ["--run", str(candidate.parent), "--dest", str(DEFAULT_WEIGHTS), "--force"]
    )
    if rc == 0 and init.resolve() == DEFAULT_WEIGHTS.resolve():
        write_state(state, st["trainer"], state_info(st), load_base(DEFAULT_WEIGHTS))
    return rc


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--state", type=Path, default=STATE, help="the campaign state file")
    p.add_argument(
        "--runs", type=Path, default=RUNS, help="logs and model.pt per phase"
    )
    p.add_argument("--scenes", default=str(ROOT / "outputs" / "train_scenes"))
    p.add_argument(
        "--init",
        type=Path,
        default=DEFAULT_WEIGHTS,
        help="the shipped weights the state is stored against",
    )
    p.add_argument(
        "--start",
        type=Path,
        default=None,
        help="the weights a new campaign starts from (default: --init)",
    )
    p.add_argument(
        "--generation",
        choices=sorted(GENERATIONS),
        default="third",
        help="the schedule (oamatcher_sfm.train.campaign.GENERATIONS)",
    )
    add_stop_arguments(p, "state written")
    p.add_argument(
        "--phase-end",
        action="store_true",
        help="stop when the current phase ends (to evaluate it with --ship)",
    )
    p.add_argument("--threads", type=positive, default=1)
    p.add_argument("--memory", **MEMORY_FLAG, default="release")
    add_device_argument(p)
    p.add_argument("--status", action="store_true", help="print the state and exit")
    p.add_argument("--ship", action="store_true", help="evaluate; ship if better")
    p.add_argument(
        "--eval-output", type=Path, default=ROOT / "outputs" / "campaign_eval"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s")
    args = parse(argv)
    try:
        if args.status:
            print(json.dumps(status(args.state, args.init), indent=1), flush=True)
            return 0
        if args.ship:
            return ship(args.state, args.eval_output, args.init)
        return train(args)
    except BrokenPipeError:  # `--status | head`
        return broken_pipe()
    except OAMatcherError as err:  # a state, start or init file that does not fit
        print(f"error: {err}", file=sys.stderr)
        return 2


def train(args: argparse.Namespace) -> int:
    """Run or resume the campaign of ``args`` until its deadline or phase end."""
    if not Path(args.scenes).is_dir():  # every phase trains on the scenes
        print(
            f"no reconstructed scenes in {args.scenes}: run "
            "`python pipelines/train_scenes.py --reconstruct-only` first "
            "(or pass --scenes).",
            file=sys.stderr,
        )
        return 2
    if args.start is not None:  # read before the data are built, to fail at once
        load_checkpoint(args.start)
    torch.set_num_threads(args.threads)
    if args.memory == "retain":
        retain_freed_memory()
    deadline = deadline_from(args.until or "", args.max_minutes)
    minutes = 0.0  # no limit
    if deadline != float("inf"):
        minutes = max((deadline - time.time()) / 60, 1e-3)
    phases = GENERATIONS[args.generation](args.scenes)
    todo = Campaign(phases, args.state, args.runs, init=args.init, start=args.start)
    # one campaign at a time: two would write the state file over each other
    lock = OutputLock(args.state.parent, f".{args.state.name}.lock", flag="--state")
    try:
        with lock:
            info = run_campaign(todo, minutes, args.device, args.phase_end)
    except KeyboardInterrupt:
        print(f"interrupted; {args.state} holds the campaign: rerun to resume")
        return 130
    print(json.dumps({k: v for k, v in info.items() if k != "history"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
