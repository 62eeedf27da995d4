"""A short CPU run overfits one real pair: graf img1 -> img2 with its true H."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from oamatcher_sfm.io.images import read_image, to_gray_float
from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.train.config import TrainConfig
from oamatcher_sfm.train.run import build_model_config
from oamatcher_sfm.train.trainer import TrainData, Trainer

SCALE = 0.2  # 800x640 -> 160x128


def _pair(root) -> tuple[dict, np.ndarray]:
    H = np.loadtxt(root / "H_img1_img2.txt")
    s = SCALE
    S = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])
    Hs = S @ H @ np.linalg.inv(S)  # the same homography in the resized frames

    def load(name):
        g = to_gray_float(read_image(root / name))
        return cv2.resize(g, (160, 128), interpolation=cv2.INTER_AREA)

    batch = {
        "image0": torch.from_numpy(load("img1.png"))[None, None],
        "image1": torch.from_numpy(load("img2.png"))[None, None],
        "H_0to1": torch.tensor(Hs, dtype=torch.float32)[None],
        "H_1to0": torch.tensor(np.linalg.inv(Hs), dtype=torch.float32)[None],
    }
    return batch, Hs


def _coarse_correct(model, batch, Hs) -> tuple[int, float]:
    """Matches at inference and the fraction whose coarse cell in B is within one
    cell (8 px) of the true position."""
    model.eval()
    with torch.no_grad():
        out = model({"image0": batch["image0"], "image1": batch["image1"]})
    model.train()
    kp0 = out["keypoints0"].double().numpy()
    kp1 = out["keypoints1_coarse"].double().numpy()
    if len(kp0) == 0:
        return 0, 0.0
    x = np.c_[kp0, np.ones(len(kp0))] @ Hs.T
    err = np.linalg.norm(x[:, :2] / x[:, 2:] - kp1, axis=1)
    return len(kp0), float(np.mean(err < 8.0))


@pytest.mark.slow
def test_overfit_one_real_pair(shared_data, tmp_path):
    batch, Hs = _pair(shared_data / "homography" / "graf")
    cfg = TrainConfig(max_matches_train=256).replace(
        # the precision the trainer picks on this machine: bf16 autocast where
        # the CPU has native bf16, fp32 elsewhere (emulated bf16 is many times
        # slower there)
        trainer__precision="auto",
        # With lr 1e-3 and no warm-up, fresh weights in bf16 sometimes collapsed
        # the coarse features (loss_e stuck at log N, 2-6 matches): 2 of 7 seeds
        # with one version of the linear attention, 1 of 7 with another, so the
        # test passed or failed by the last bits of a sum. 5e-4 after 10 warm-up
        # steps, 90 steps: 7 of 7 seeds overfit (last losses 1.6-3.5, 161-191
        # matches, 97-100 % within a cell).
        optim__warmup_steps=10,
        optim__lr=5e-4,
    )
    torch.manual_seed(0)
    tr = Trainer(OAMatcher(build_model_config(cfg)), cfg, tmp_path, TrainData(None))
    n_before, ok_before = _coarse_correct(tr.pm.compute, batch, Hs)
    losses = [tr.train_step(batch)["loss"] for _ in range(90)]
    n_after, ok_after = _coarse_correct(tr.pm.compute, batch, Hs)
    assert np.mean(losses[-3:]) < losses[0] / 3  # 23.8 -> 1.6 (bf16, seed 0)
    assert ok_before < 0.1 and n_after >= 20 and ok_after > 0.5  # 0.00 -> 0.98 (bf16)
