"""The shipped checkpoint: it loads, its card is honest, and it still matches real
pairs at least as well as the floors measured when it was shipped (MODEL_CARD.md).
"""

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from oamatcher_sfm import Matcher, MatcherConfig
from oamatcher_sfm.eval.metrics import corner_error, warp_points
from oamatcher_sfm.matcher import DEFAULT_WEIGHTS
from oamatcher_sfm.model.checkpoint import load_checkpoint

CARD = Path(__file__).resolve().parents[1] / "MODEL_CARD.md"

# Floors from the shipped file (measured at shipping, fp32 on the CPU: img2 4407
# matches, 84.1 % under 3 px, corner error 1.88 px; img3 3144, 62.5 %, 3.28 px),
# with a margin for floating-point differences across machines.
FLOORS = {
    2: {"matches": 3900, "precision3": 0.78, "corner_px": 3.0},
    3: {"matches": 2700, "precision3": 0.56, "corner_px": 5.0},
}
SAMPLE_FLOORS = {"reprojection_px": 1.5, "center_rel": 0.02, "rotation_deg": 1.0}


def test_card_names_the_shipped_file():
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 25e6
    digest = hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    card = CARD.read_text()
    assert digest in card, "MODEL_CARD.md must give the shipped file's sha256"
    _, meta = load_checkpoint(DEFAULT_WEIGHTS, "cpu")
    step = int(re.search(r"training steps: (\d+)", card).group(1))
    assert meta["extra"]["step"] == step


@pytest.fixture(scope="module", params=["fp32", "bf16"])
def matcher(request):
    """Both arithmetics keep the floors: bf16 is the default where it is native.
    The floors are the network's: its matches, not refined in the photos."""
    conf = MatcherConfig(precision=request.param, device="cpu", photo_refine=False)
    return Matcher(conf=conf)


@pytest.mark.parametrize("k", sorted(FLOORS))
def test_shipped_model_matches_graf_above_its_floor(shared_data, matcher, k):
    root = shared_data / "homography" / "graf"
    out = matcher.match(root / "img1.png", root / f"img{k}.png")
    H_gt = np.loadtxt(root / f"H_img1_img{k}.txt")
    k0, k1 = out["keypoints0"], out["keypoints1"]
    err = np.linalg.norm(warp_points(k0, H_gt) - k1, axis=1)
    H, _ = cv2.findHomography(k0, k1, cv2.RANSAC, 3.0)
    h, w = cv2.imread(str(root / "img1.png")).shape[:2]
    report = {
        "matches": len(k0),
        "precision3": float((err < 3).mean()),
        "corner_px": corner_error(H, H_gt, w, h),
    }
    floor = FLOORS[k]
    print(json.dumps(report))
    assert report["matches"] >= floor["matches"], report
    assert report["precision3"] >= floor["precision3"], report
    assert report["corner_px"] <= floor["corner_px"], report


@pytest.mark.slow
def test_default_reconstruction_of_the_sample(tmp_path, monkeypatch):
    """The README's main job: the shipped model reconstructs the embedded sample."""
    from oamatcher_sfm.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    out = tmp_path / "run"
    assert main(["reconstruct", "--output", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    gt = s["ground_truth"]
    print(json.dumps({k: gt[k] for k in gt if not isinstance(gt[k], list)}))
    # the SfM cap of network matches per pair bounds the points (EXPERIMENTS.md)
    assert s["registered"] == 10 and s["points3D"] > 4000
    assert s["mean_reprojection_error"] < SAMPLE_FLOORS["reprojection_px"]
    assert gt["center_error_rel_median"] < SAMPLE_FLOORS["center_rel"]
    assert gt["rotation_error_median"] < SAMPLE_FLOORS["rotation_deg"]


def test_shipping_does_not_replace_a_checkpoint_unasked(tmp_path):
    # ship_checkpoint wrote --dest (by default the package's own checkpoint)
    # whether or not a file was there.
    import subprocess
    import sys

    from oamatcher_sfm.model.checkpoint import save_checkpoint
    from oamatcher_sfm.model.config import preset
    from oamatcher_sfm.model.oamatcher import OAMatcher

    save_checkpoint(tmp_path / "run" / "model.pt", OAMatcher(preset("small")))
    dest = tmp_path / "shipped.pt"
    dest.write_bytes(b"the checkpoint shipped before")
    script = Path(__file__).resolve().parents[1] / "pipelines" / "ship_checkpoint.py"
    argv = [sys.executable, str(script), "--run", str(tmp_path / "run")]
    proc = subprocess.run(
        [*argv, "--dest", str(dest)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: {dest} exists; pass --force to replace")
    assert dest.read_bytes() == b"the checkpoint shipped before"


def test_shipping_takes_a_model_pt_and_prints_valid_json(tmp_path):
    # --run RUN/model.pt read RUN/model.pt/model.pt ("does not exist"), and a
    # model with no match on graf printed "agreement_with_fp32": NaN
    import subprocess
    import sys

    import torch

    from oamatcher_sfm.model.checkpoint import save_checkpoint
    from oamatcher_sfm.model.config import preset
    from oamatcher_sfm.model.oamatcher import OAMatcher

    model = tmp_path / "run" / "model.pt"
    net = OAMatcher(preset("small"))
    torch.nn.init.zeros_(net.backbone.conv1.weight)  # a network that matches nothing
    save_checkpoint(model, net)
    script = Path(__file__).resolve().parents[1] / "pipelines" / "ship_checkpoint.py"
    dest = tmp_path / "shipped.pt"
    argv = [sys.executable, str(script), "--run", str(model), "--dest", str(dest)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]

    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    report = json.loads(proc.stdout, parse_constant=refuse)
    assert report["path"] == str(dest) and dest.is_file()
    assert report["matches_fp32"] == 0 and report["agreement_with_fp32"] is None
