"""pipelines/compare_presets.py: its wait for the two training runs, with stand-in
runs that behave as train_default.py does on signals (the first: save after the
step, exit 130; a second: abort)."""

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

RUN = r"""
import signal, sys, time
got = []
def on(sig, frame):
    got.append(sig)
    if len(got) > 1:
        sys.exit(2)
signal.signal(signal.SIGINT, on)
signal.signal(signal.SIGTERM, on)
if sys.argv[2] != "0":
    sys.exit(int(sys.argv[2]))
open(sys.argv[1], "w").write("ready")
t = time.time()
while not got and time.time() - t < 60:
    time.sleep(0.05)
time.sleep(0.3)  # the step ends
open(sys.argv[1], "w").write(" ".join(map(str, got)))
sys.exit(130 if got else 0)
"""


def _runs(tmp_path, codes):
    procs = {}
    for name, code in codes.items():
        cmd = [sys.executable, "-c", RUN, str(tmp_path / name), str(code)]
        procs[name] = subprocess.Popen(cmd, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and not all(
        (tmp_path / n).is_file() for n, c in codes.items() if c == 0
    ):
        time.sleep(0.05)
    return procs


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["INT", "TERM"])
def test_a_signal_to_the_script_reaches_each_run_once(pipeline_script, tmp_path, sig):
    script = pipeline_script("compare_presets")
    # What the handlers were (SIGINT is ignored when the tests run in a background
    # job of a shell without job control, so no fixed value is assumed).
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    procs = _runs(tmp_path, {"small": 0, "paper": 0})
    threading.Timer(0.5, os.kill, (os.getpid(), sig)).start()
    done = script.wait_all(procs)
    assert [code for code, _ in done.values()] == [130, 130]
    for name in procs:  # each run saw one signal, not two (which would abort it)
        assert (tmp_path / name).read_text() == str(int(sig))
    assert all(cpu > 0 for _, cpu in done.values())
    assert {s: signal.getsignal(s) for s in before} == before  # handlers restored


def test_a_failed_run_stops_the_other(pipeline_script, tmp_path):
    script = pipeline_script("compare_presets")
    procs = _runs(tmp_path, {"small": 3, "paper": 0})
    done = script.wait_all(procs)
    assert done["small"][0] == 3 and done["paper"][0] == 130
    assert (tmp_path / "paper").read_text() == str(int(signal.SIGTERM))
