"""The campaign: one state file, rewritten in place, from which a run resumes
mid-phase or at the next phase with nothing else on disk; and the ship rule."""

from __future__ import annotations

import json
import os
import shutil
import socket

import numpy as np
import pytest
import torch

from oamatcher_sfm.errors import CheckpointError
from oamatcher_sfm.train import campaign
from oamatcher_sfm.train.campaign import (
    Campaign,
    Phase,
    read_state,
    run_campaign,
    should_ship,
)
from oamatcher_sfm.train.config import TrainConfig
from oamatcher_sfm.train.optim import lr_factor
from oamatcher_sfm.train.trainer import Trainer


def _base(photos) -> TrainConfig:
    return TrainConfig(max_matches_train=32).replace(
        data__root=str(photos),
        data__height=64,
        data__width=96,
        data__val_pairs=1,
        data__num_workers=0,
        optim__lr=1e-3,
        optim__warmup_steps=2,
        trainer__precision="fp32",
        trainer__validate_every=2,
        trainer__log_every=1,
    )


def _steps(run_dir) -> list[int]:
    lines = (run_dir / "losses.jsonl").read_text().splitlines()
    return [json.loads(x)["step"] for x in lines]


def test_campaign_resumes_from_the_state_file_alone(shared_data, tmp_path, monkeypatch):
    base = _base(shared_data / "train_photos")
    a = Phase("a", 2)
    b = Phase("b", 3, (("data__rotation", 90.0), ("data__scale", (0.5, 2.0))))
    state, runs = tmp_path / "state.pt", tmp_path / "runs"
    info = run_campaign(Campaign((a,), state, runs, base), device="cpu")
    assert info["phase"] == 1 and info["carry"]
    st = read_state(state)
    assert st["trainer"]["step"] == 2 and [h["phase"] for h in st["history"]] == ["a"]
    moments = st["trainer"]["optimizer"]["state"][0]  # backbone.conv1.weight
    assert moments["exp_avg_sq"].shape == moments["exp_avg"].shape
    assert moments["exp_avg_sq"].min() > 0 and not moments["exp_avg"].any()
    raw = torch.load(state, weights_only=False)["trainer"]
    assert "exp_avg" not in raw["optimizer"]["state"][0]  # the first moment: dropped
    assert set(raw["optimizer"]["state"][0]["exp_avg_sq"]) == {"rows", "cols", "shape"}
    weights_a = st["trainer"]["model"]["state_dict"]
    # Without a base checkpoint the weights are stored as they are.
    assert torch.equal(
        raw["model"]["state_dict"]["backbone.conv1.weight"],
        weights_a["backbone.conv1.weight"],
    )

    # Phase b stops after one step (an interrupted run): the state says so.
    real_fit = Trainer.fit
    monkeypatch.setattr(
        campaign.CampaignTrainer, "fit", lambda s, max_steps: real_fit(s, 1)
    )
    info = run_campaign(Campaign((a, b), state, runs, base), device="cpu")
    assert info["phase"] == 1 and not info["carry"]
    st = read_state(state)
    assert st["trainer"]["step"] == 1 and st["phase_name"] == "b"
    assert st["trainer"]["train_config"]["data"]["rotation"] == 90.0
    changed = st["trainer"]["model"]["state_dict"]["backbone.conv1.weight"]
    assert not torch.equal(changed, weights_a["backbone.conv1.weight"])

    # Resume on a "new machine": only the state file exists.
    monkeypatch.undo()
    shutil.rmtree(runs)
    info = run_campaign(Campaign((a, b), state, runs, base), device="cpu")
    assert info["phase"] == 2 and _steps(runs / "b") == [2, 3]
    st = read_state(state)
    assert st["trainer"]["step"] == 3
    steps = [(h["phase"], h["step"]) for h in st["history"]]
    assert steps == [("a", 2), ("b", 1), ("b", 2), ("b", 3)]
    assert st["cpu_hours"] > 0
    assert len(list(tmp_path.glob("state*"))) == 1  # replaced in place


def test_ship_rule_needs_no_loss_beyond_noise_and_one_clear_gain():
    def spread(*changes):  # dicts metric -> (difference, standard error)
        base = {m: (0.0, 0.01) for m in campaign.SHIP_METRICS}
        for c in changes:
            base.update(c)
        return {m: {"difference": d, "standard_error": e} for m, (d, e) in base.items()}

    assert not should_ship(spread())  # level everywhere
    gain = {"strecha_auc@5": (0.05, 0.01)}
    assert should_ship(spread(gain))  # five standard errors better
    # lower by half a standard error elsewhere: noise, still shipped; by two: not
    assert should_ship(spread(gain, {"scannet_auc@20": (-0.005, 0.01)}))
    assert not should_ship(spread(gain, {"scannet_auc@20": (-0.02, 0.01)}))
    # a gain inside two standard errors is not one
    assert not should_ship(spread({"strecha_auc@5": (0.015, 0.01)}))
    with pytest.raises(KeyError, match="scannet"):
        should_ship({m: v for m, v in spread().items() if "scannet" not in m})


def test_next_generation_covers_the_recipe():
    phases = campaign.next_generation("scenes_dir")
    cfgs = [p.config(campaign.base_config()) for p in phases]
    assert all("colmap" in c.data.kind and c.data.scenes == "scenes_dir" for c in cfgs)
    first, wide, final = cfgs
    assert first.data.kind == "homography+colmap" and first.optim.lr < 5e-4
    assert first.data.rotation == 30.0 and first.data.scale == (0.7, 1.4)
    assert "synthetic" in wide.data.kind and wide.data.scale[1] == 4.0
    assert wide.optim.lr == first.optim.lr and wide.optim.decay_every == 1000
    assert final.data.max_side == 840 and final.data.width == 840
    # the last phase ends annealed: at least three halvings within its steps
    assert final.optim.lr <= wide.optim.lr / 2
    assert lr_factor(phases[2].steps - 1, final.optim) <= 1 / 8
    assert all(c.data.rotation >= 90 and c.data.perspective >= 0.3 for c in cfgs[1:])


def test_the_third_generation_anneals_where_wide_ended():
    wide = campaign.next_generation("scenes_dir")[1]
    (anneal,) = campaign.anneal_generation("scenes_dir")
    assert campaign.GENERATIONS["third"] is campaign.anneal_generation
    w, a = (p.config(campaign.base_config()) for p in (wide, anneal))
    for field in ("kind", "scenes", "max_side", "rotation", "scale", "perspective"):
        assert getattr(a.data, field) == getattr(w.data, field), field
    ended = w.optim.lr * lr_factor(wide.steps - 1, w.optim)
    assert a.optim.lr == pytest.approx(ended)  # 5e-5: no jump up from wide's end
    assert lr_factor(anneal.steps - 1, a.optim) == pytest.approx(1 / 8)
    assert a.trainer.seed != w.trainer.seed  # not wide's first pairs again


def test_a_state_resumes_only_its_own_schedule(shared_data, tmp_path):
    base = _base(shared_data / "train_photos")
    state, runs = tmp_path / "state.pt", tmp_path / "runs"
    run_campaign(Campaign((Phase("a", 1),), state, runs, base), device="cpu")
    before = state.read_bytes()
    other = Campaign((Phase("a", 2),), state, runs, base)
    with pytest.raises(CheckpointError, match=r"state\.pt holds a campaign of another"):
        run_campaign(other, device="cpu")
    assert state.read_bytes() == before  # nothing overwritten
    # Phases after the current one may be changed or added.
    longer = Campaign((Phase("a", 1), Phase("b", 1)), state, runs, base)
    info = run_campaign(longer, device="cpu")
    assert info["phase"] == 2 and info["schedule"] == [("a", 1), ("b", 1)]


def test_the_current_phase_may_change_until_it_starts(tmp_path):
    path, ours = tmp_path / "state.pt", (Phase("a", 1), Phase("b", 2))
    started = {"phase": 1, "carry": False, "schedule": [("a", 1), ("b", 3)]}
    with pytest.raises(CheckpointError, match="another schedule"):
        campaign._check_schedule(path, started, ours)
    waiting = dict(started, carry=True)  # "a" done, "b" not begun
    campaign._check_schedule(path, waiting, ours)
    assert waiting["schedule"] == [("a", 1), ("b", 2)]
    changed_done = dict(waiting, schedule=[("a", 2), ("b", 2)])
    with pytest.raises(CheckpointError, match="another schedule"):
        campaign._check_schedule(path, changed_done, ours)


def test_second_moments_factor_back():
    # A rank-one second moment (what Adafactor assumes) comes back exactly;
    # vectors are kept element by element (bfloat16).
    v2 = torch.outer(torch.rand(6) + 0.1, torch.rand(12) + 0.1).view(6, 3, 4)
    v1 = torch.rand(5) + 0.1
    opt = {
        "param_groups": [],
        "state": {
            0: {
                "step": torch.tensor(7.0),
                "exp_avg": torch.ones(6, 3, 4),
                "exp_avg_sq": v2,
            },
            1: {"step": torch.tensor(7.0), "exp_avg": torch.ones(5), "exp_avg_sq": v1},
        },
    }
    back = campaign._expand(campaign._compact(opt))["state"]
    assert torch.allclose(back[0]["exp_avg_sq"], v2, rtol=1e-5)
    assert torch.allclose(back[1]["exp_avg_sq"], v1, rtol=1e-2)
    assert back[0]["step"] == 7 and not back[0]["exp_avg"].any()


def test_campaign_starts_from_the_shipped_weights(shared_data, tmp_path):
    from oamatcher_sfm.matcher import DEFAULT_WEIGHTS
    from oamatcher_sfm.model.checkpoint import load_checkpoint, save_checkpoint

    base = _base(shared_data / "train_photos")  # refines 32 matches, shipped 256
    state, runs = tmp_path / "state.pt", tmp_path / "runs"
    one = Campaign((Phase("a", 1),), state, runs, base, DEFAULT_WEIGHTS)
    run_campaign(one)
    shipped, _ = load_checkpoint(DEFAULT_WEIGHTS)
    got = read_state(state, campaign.load_base(DEFAULT_WEIGHTS))
    got = got["trainer"]["model"]["state_dict"]
    w0 = shipped.state_dict()["backbone.conv1.weight"]
    step = (got["backbone.conv1.weight"] - w0).abs().max()
    assert 0 < step < 1e-2  # one small step away from the shipped weights

    # Stored as int8 changes to the shipped weights: small enough to commit, and
    # within 1/254 of each tensor's largest change of the trainer's fp32 weights.
    assert state.stat().st_size < 5e6
    exact = load_checkpoint(runs / "a" / "model.pt")[0].state_dict()
    for name, w in shipped.state_dict().items():
        if w.is_floating_point():
            change = (exact[name] - w).abs().max()
            assert (
                got[name] - exact[name]
            ).abs().max() <= change / 254 + 1e-6 * w.abs().max(), name
    # Read against other weights, or none, it is refused by name.
    trained, _ = load_checkpoint(runs / "a" / "model.pt")
    other = save_checkpoint(tmp_path / "other.pt", trained)
    for ref in (campaign.load_base(other), None):
        with pytest.raises(CheckpointError, match=r"state\.pt stores its weights"):
            read_state(state, ref)


def test_a_new_campaign_starts_from_other_weights_stored_against_the_shipped(
    shared_data, tmp_path, caplog
):
    from oamatcher_sfm.matcher import DEFAULT_WEIGHTS
    from oamatcher_sfm.model.checkpoint import load_checkpoint, save_checkpoint

    shipped, _ = load_checkpoint(DEFAULT_WEIGHTS)
    key = "backbone.conv1.weight"
    moved = {k: v.clone() for k, v in shipped.state_dict().items()}
    moved[key] += 0.05  # far more than one step of training moves it
    shipped.load_state_dict(moved)
    start = save_checkpoint(tmp_path / "start.pt", shipped)

    base = _base(shared_data / "train_photos")
    state, runs = tmp_path / "state.pt", tmp_path / "runs"
    phases = (Phase("a", 1), Phase("b", 1))
    todo = Campaign(phases, state, runs, base, DEFAULT_WEIGHTS, start)
    run_campaign(todo, phase_end=True)
    got = read_state(state, campaign.load_base(DEFAULT_WEIGHTS))
    w = got["trainer"]["model"]["state_dict"][key]
    assert (w - moved[key]).abs().max() < 1e-2  # from start, not from the init
    assert (w - moved[key] + 0.05).abs().min() > 0.03
    # Resumed, the state is what continues; start is named as not used.
    run_campaign(todo)
    assert "start.pt is not used" in caplog.text
    assert read_state(state, campaign.load_base(DEFAULT_WEIGHTS))["phase"] == 2


def test_campaign_script_status_and_export(pipeline_script, shared_data, tmp_path):
    from oamatcher_sfm.model.checkpoint import load_checkpoint

    script = pipeline_script("train_campaign")
    base = _base(shared_data / "train_photos")
    state = tmp_path / "state.pt"
    phases = (Phase("a", 2), Phase("b", 2))
    run_campaign(Campaign(phases, state, tmp_path / "runs", base))
    st = script.status(state, None)
    assert st["phase"] == "done" and st["phase_index"] == 2 and st["step"] == 0
    assert st["weights"] == {"phase": "b", "step": 2} and st["last_validation"]
    model_pt = script.export_model(read_state(state), tmp_path / "model.pt")
    model, meta = load_checkpoint(model_pt)
    assert meta["extra"]["phase"] == "b" and meta["extra"]["step"] == 2
    saved = read_state(state)["trainer"]["model"]["state_dict"]
    key = "backbone.conv1.weight"
    assert torch.equal(model.state_dict()[key], saved[key])


def test_campaign_script_without_scenes_says_how_to_make_them(
    pipeline_script, tmp_path, capsys
):
    script = pipeline_script("train_campaign")
    state = tmp_path / "state.pt"
    argv = ["--scenes", str(tmp_path / "none"), "--state", str(state)]
    assert script.main(argv) == 2
    assert "train_scenes.py --reconstruct-only" in capsys.readouterr().err
    assert not state.exists()


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--until", "25:00", "'25:00' is not HH:MM"),  # was a ValueError traceback
        ("--max-minutes", "-1", "must be 0 or more, got -1"),
        ("--threads", "0", "must be 1 or more, got 0"),
    ],
)
def test_campaign_script_malformed_options_are_one_line(
    pipeline_script, flag, value, says, capsys
):
    script = pipeline_script("train_campaign")
    with pytest.raises(SystemExit) as exit_:
        script.main([flag, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: {says}" in err and "Traceback" not in err


def test_campaign_script_refuses_a_bad_start_or_state_in_one_sentence(
    pipeline_script, tmp_path, capsys
):
    script = pipeline_script("train_campaign")
    state, scenes = tmp_path / "state.pt", tmp_path / "scenes"
    scenes.mkdir()
    argv = ["--scenes", str(scenes), "--state", str(state), "--max-minutes", "1"]
    assert script.main([*argv, "--start", str(tmp_path / "gone.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "gone.pt does not exist" in err
    assert "Traceback" not in err and not state.exists()
    state.write_bytes(b"not a campaign")  # kept as it is, named in the message
    assert script.main(argv) == 2
    err = capsys.readouterr().err
    assert "state.pt" in err and "Traceback" not in err
    assert state.read_bytes() == b"not a campaign"
    state.unlink()  # a campaign running in another process holds the state file
    lock = tmp_path / ".state.pt.lock"
    other = {"pid": os.getppid(), "host": socket.gethostname(), "command": "train"}
    lock.write_text(json.dumps(other))
    assert script.main(argv) == 2
    err = capsys.readouterr().err
    assert f"--state {tmp_path} is in use by another run (pid {os.getppid()}" in err
    assert not state.exists() and lock.exists()


def test_campaign_stops_at_the_end_of_a_phase_when_asked(
    pipeline_script, shared_data, tmp_path
):
    base = _base(shared_data / "train_photos")
    state, runs = tmp_path / "state.pt", tmp_path / "runs"
    todo = Campaign((Phase("a", 2), Phase("b", 1)), state, runs, base)
    info = run_campaign(todo, device="cpu", phase_end=True)
    assert info["phase"] == 1 and info["carry"] and not (runs / "b").exists()
    assert read_state(state)["trainer"]["step"] == 2
    # The phase to run, and the phase and step that wrote the weights.
    st = pipeline_script("train_campaign").status(state, None)
    weights = {"phase": "a", "step": 2}
    assert (st["phase"], st["step"], st["weights"]) == ("b", 0, weights)
    info = run_campaign(todo, device="cpu")  # then on to the next phase
    assert info["phase"] == 2 and _steps(runs / "b") == [1]


def test_campaign_stops_at_its_deadline(shared_data, tmp_path):
    base = _base(shared_data / "train_photos")
    state = tmp_path / "state.pt"
    # The deadline passes while the datasets are built: at most one step follows.
    todo = Campaign((Phase("a", 50),), state, tmp_path / "runs", base)
    info = run_campaign(todo, 1e-4)
    assert info["phase"] == 0 and read_state(state)["trainer"]["step"] <= 1


@pytest.mark.parametrize("at", [1, 2])  # mid-phase, and on the phase's last step
def test_campaign_sigterm_writes_the_state_and_says_so(
    shared_data, tmp_path, monkeypatch, at
):
    import signal

    base = _base(shared_data / "train_photos").replace(trainer__validate_every=0)
    state = tmp_path / "state.pt"
    real_step = Trainer.train_step

    def step_then_signal(self, batch):
        out = real_step(self, batch)
        if self.step == at:
            signal.raise_signal(signal.SIGTERM)  # as a job scheduler would
        return out

    monkeypatch.setattr(Trainer, "train_step", step_then_signal)
    todo = Campaign((Phase("a", 2), Phase("b", 5)), state, tmp_path / "runs", base)
    with pytest.raises(KeyboardInterrupt):
        run_campaign(todo, device="cpu")
    st = read_state(state)
    assert st["trainer"]["step"] == at  # the step in progress was kept
    assert (st["phase"], st["carry"]) == ((0, False) if at == 1 else (1, True))
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handler restored


def test_shipping_rewrites_the_state_against_the_new_weights(
    pipeline_script, shared_data, tmp_path, monkeypatch
):
    from oamatcher_sfm.matcher import DEFAULT_WEIGHTS

    script = pipeline_script("train_campaign")
    shipped = shutil.copy(DEFAULT_WEIGHTS, tmp_path / "shipped.pt")
    monkeypatch.setattr(script, "DEFAULT_WEIGHTS", shipped)
    monkeypatch.setattr(script, "RUNS", tmp_path / "runs")
    better = {m: 1.0 for m in campaign.SHIP_METRICS}
    monkeypatch.setattr(
        script,
        "dev_figures",
        lambda w, out: better if w else dict(better, **{"strecha_auc@5": 0.5}),
    )
    gain = {m: {"difference": 0.5, "standard_error": 0.1} for m in better}
    monkeypatch.setattr(script, "spread", lambda output, new, old: gain)
    base = _base(shared_data / "train_photos")
    state = tmp_path / "state.pt"
    run_campaign(Campaign((Phase("a", 1),), state, tmp_path / "runs", base, shipped))
    old = campaign.load_base(shipped)
    trained = read_state(state, old)["trainer"]["model"]["state_dict"]

    assert script.ship(state, tmp_path / "eval", shipped) == 0
    new = campaign.load_base(shipped)
    assert new[0] != old[0]  # the shipped weights changed (fp16 of the campaign's)
    with pytest.raises(CheckpointError, match="stores its weights"):
        read_state(state, old)
    again = read_state(state, new)["trainer"]["model"]["state_dict"]
    key = "backbone.conv1.weight"
    change = (trained[key] - old[1][key]).abs().max()
    assert (again[key] - trained[key]).abs().max() <= change / 254


def test_ship_spread_is_the_dev_figures_difference_with_its_noise(
    pipeline_script, tmp_path
):
    import csv
    import math

    from oamatcher_sfm.eval import homography, pose

    script = pipeline_script("train_campaign")
    rng = np.random.default_rng(0)
    n = 40
    hard = rng.exponential(4.0, n)
    runs = {"new": hard * 0.8, "old": hard}
    runs["old"][3] = math.inf  # a failure: written as inf, as the evals write it
    summaries = {}
    for name, errors in runs.items():
        for folder, column, _ in script.PAIR_ERRORS.values():
            d = tmp_path / folder / name
            d.mkdir(parents=True, exist_ok=True)
            with open(d / "pairs.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["scene", "image0", "image1", column])
                w.writerows(
                    [["s", f"{i}.jpg", f"{i + 1}.jpg", e] for i, e in enumerate(errors)]
                )
        common = {"failure": "", "num_matches": 1, "num_inliers": 1, "time_s": 0.1}
        common.update({f"mma@{t}px": 1.0 for t in (1, 3, 5)})
        rows = [
            dict(
                common,
                corner_err=e,
                covisible_err=e,
                match_precision=1.0,
                pose_err=e,
                precision=1.0,
            )
            for e in errors
        ]
        h = homography.summarize(rows, homography.HomographyEvalConfig())
        p = pose.summarize(rows, pose.PoseEvalConfig())
        summaries[name] = {
            "homography_corner<3px": h["corner<3px"],
            "strecha_auc@5": p["auc@5"],
            "scannet_auc@20": p["auc@20"],
        }
    out = script.spread(tmp_path, "new", "old")
    assert out.keys() == set(campaign.SHIP_METRICS)
    for metric, s in out.items():  # the difference of the figures the evals report
        want = summaries["new"][metric] - summaries["old"][metric]
        assert s["difference"] == pytest.approx(want) and want > 0
        assert 0 < s["standard_error"] < s["difference"]
    (tmp_path / "strecha" / "old" / "pairs.csv").write_text(
        "scene,image0,image1,pose_err\n"
    )
    with pytest.raises(SystemExit, match="other pairs"):
        script.spread(tmp_path, "new", "old")
