"""Training tests run single-threaded: the machine is shared, and oversubscribed
OpenMP threads make tiny steps tens of times slower than one thread. A training
command run in the test process records its request to retain freed memory
(process-wide, for the rest of the process) instead of making it."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def retain_requests(monkeypatch):
    """The calls a training command made to retain freed memory."""
    from oamatcher_sfm.train import run

    calls = []
    monkeypatch.setattr(run, "retain_freed_memory", lambda: calls.append(1) or True)
    return calls


@pytest.fixture(scope="session")
def colmap_scene(tmp_path_factory):
    """A COLMAP scene folder: the embedded sample's images/ and its SIFT
    reconstruction (sparse/0), made here (about half a minute)."""
    from oamatcher_sfm.data.sample import ensure_sample
    from oamatcher_sfm.sfm.reconstruct import (
        SAMPLE_PAIRS,
        ReconstructConfig,
        reconstruct,
    )

    root = tmp_path_factory.mktemp("colmap")
    sample = ensure_sample(root / "sample")
    rec = root / "scene"
    conf = ReconstructConfig(matcher="sift", pairs=SAMPLE_PAIRS, progress=False)
    summary = reconstruct(sample / "images", rec, conf)
    assert summary["registered"] == 10
    (rec / "images").symlink_to(sample / "images")
    return rec
