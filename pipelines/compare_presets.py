"""The ``small`` and ``paper`` network presets trained for the same CPU time.

    python pipelines/compare_presets.py --minutes 60 --out runs/presets

Both run the default checkpoint's recipe (``pipelines/train_default.py``:
homography pairs of ``train_photos`` at 240x320, its optimiser and schedule) from
fresh weights, side by side, one torch thread each, for the same wall-clock
minutes: on a machine with a core per run that is the same CPU time, and each
run's own CPU seconds (its data worker included) are measured and printed. Then
each run's final weights go through the dev homography benchmark
(``pipelines/eval_homography.py``). Prints one JSON object: per preset the steps,
CPU seconds, seconds per step, the validation curve (CCM@3, median corner
error and precision on the held-out photos) and the dev figures. Rerunning with the same
``--out`` resumes both runs (``last.pt``) for ``--minutes`` more.
"""

from __future__ import annotations

import argparse
import json
import os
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
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def wait_cpu_seconds(proc: subprocess.Popen) -> float:
    """Wait for ``proc``; its CPU seconds, user + system, with its reaped children."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"training run {proc.args} failed ({proc.returncode})")
    return usage.ru_utime + usage.ru_stime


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
    procs = {
        name: start(name, args.out / name, args.minutes, every)
        for name, every in zip(PRESETS, args.validate_every, strict=True)
    }
    cpu = {name: wait_cpu_seconds(proc) for name, proc in procs.items()}
    print(json.dumps(report(args.out, cpu), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
