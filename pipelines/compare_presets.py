"""The ``small`` and ``paper`` network presets trained for the same CPU time.

    python pipelines/compare_presets.py --minutes 60 --out runs/presets

Both run the default checkpoint's recipe (``pipelines/train_default.py``:
homography pairs of ``train_photos`` at 240x320, its optimiser and schedule) from
fresh weights, side by side, one torch thread each, for the same wall-clock
minutes: on a machine with a core per run that is the same CPU time, and each
run's own CPU seconds (its data worker included) are measured, summed over reruns
in ``OUT/cpu_seconds.json`` and printed. Then each run's final weights go through
the dev homography benchmark (``pipelines/eval_homography.py``). Prints one JSON
object: per preset the steps, CPU seconds, CPU seconds per step, the validation
curve (CCM@3, median corner error and precision on the held-out photos) and the
dev figures. Rerunning with the same ``--out`` resumes both runs (``last.pt``) for
``--minutes`` more; Ctrl-C saves both runs after their step.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ("small", "paper")
VAL_KEYS = ("step", "ccm@3", "corner_err_median", "precision@3")
DEV_KEYS = ("corner<3px", "corner<5px", "covisible<3px", "corner_median_px")


def start(preset: str, out: Path, minutes: float, validate_every: int):
    """One training run of ``preset`` as a child process with one torch thread."""
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        str(ROOT / "pipelines" / "train_default.py"),
        *("--model-preset", preset, "--out", str(out), "--threads", "1"),
        *("--max-minutes", str(minutes), "--validate-every", str(validate_every)),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(out / "train.log", "a") as log:
        return subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )


def wait_all(procs: dict[str, subprocess.Popen]) -> dict[str, tuple[int, float]]:
    """Wait for every run: its exit code and CPU seconds (user + system, its data
    worker included). The runs have sessions of their own, so a terminal's Ctrl-C
    or a SIGTERM reaches them from here, once per signal to this script, whoever
    sent it: the first makes them save after their step and exit 130, a second
    aborts them. A failed run stops the other one the same way (SIGTERM)."""

    def forward(signum: int, frame: object) -> None:
        for proc in procs.values():
            if proc.returncode is None:  # send_signal skips a run just reaped
                proc.send_signal(signum)

    done: dict[str, tuple[int, float]] = {}
    before = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for name, proc in procs.items():
            _, status, usage = os.wait4(proc.pid, 0)  # retried after a signal
            proc.returncode = code = os.waitstatus_to_exitcode(status)
            done[name] = (code, usage.ru_utime + usage.ru_stime)
            if code not in (0, 130):
                forward(signal.SIGTERM, None)
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    return done


def add_cpu_seconds(out: Path, done: dict[str, tuple[int, float]]) -> dict:
    """The CPU seconds of every run so far (``out/cpu_seconds.json``): a rerun
    resumes the runs, so their CPU time adds up across invocations."""
    path = out / "cpu_seconds.json"
    total = json.loads(path.read_text()) if path.is_file() else {}
    for name, (_, seconds) in done.items():
        total[name] = total.get(name, 0.0) + seconds
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(total))
    tmp.replace(path)
    return total


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def dev_homography(weights: Path, output: Path) -> dict[str, float]:
    """The dev homography figures of ``weights`` (eval_homography's summary)."""
    sys.path.insert(0, str(ROOT / "pipelines"))
    import eval_homography

    if eval_homography.run(output, ["oamatcher"], str(weights), "auto", True) != 0:
        raise SystemExit(f"eval_homography failed for {weights}")
    name = eval_homography.run_name("oamatcher", str(weights))
    summary = json.loads((output / "homography" / name / "summary.json").read_text())
    return {k: summary[k] for k in DEV_KEYS}


def report(out: Path, cpu: dict[str, float]) -> dict:
    """Per preset: steps, CPU time, validation curve and dev figures."""
    res = {}
    for preset in PRESETS:
        run = out / preset
        val = read_jsonl(run / "val.jsonl")
        steps = val[-1]["step"]
        res[preset] = {
            "steps": steps,
            "cpu_s": round(cpu[preset], 1),
            "cpu_s_per_step": round(cpu[preset] / max(steps, 1), 2),
            "validation": [{k: v[k] for k in VAL_KEYS} for v in val],
            "dev_homography": dev_homography(run / "model.pt", out / "eval"),
        }
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock per run")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "presets")
    p.add_argument(
        "--validate-every",
        type=int,
        nargs=2,
        default=(250, 75),
        metavar=("SMALL", "PAPER"),
        help="steps between validations (paper steps cost ~3.4x small ones)",
    )
    args = p.parse_args(argv)
    above = next((d for d in (args.out, *args.out.parents) if d.exists()), None)
    if above is not None and not above.is_dir():  # before two runs start
        p.error(f"--out {args.out} cannot be a folder: {above} is a file")
    procs = {
        name: start(name, args.out / name, args.minutes, every)
        for name, every in zip(PRESETS, args.validate_every, strict=True)
    }
    done = wait_all(procs)
    cpu = add_cpu_seconds(args.out, done)
    failed = {n: code for n, (code, _) in done.items() if code not in (0, 130)}
    if failed:
        print(f"training failed: {failed}; see {args.out}/*/train.log", file=sys.stderr)
        return 1
    if any(code == 130 for code, _ in done.values()):
        print("interrupted: both runs saved; rerun the same command to resume")
        return 130
    print(json.dumps(report(args.out, cpu), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
