"""What the encoder-recipe experiments rely on: probes while training, SIGReg settings that change
only the training signal, and --init-from across MuJoCo builds."""

import dataclasses
import json

import numpy as np
import pytest

from conftest import tiny_config
from torchrl_pcjepa.models import PointJEPA
from torchrl_pcjepa.monitor import ProbeMonitor
from torchrl_pcjepa.train import train


def _cfg():
    cfg = tiny_config("reacher")
    cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = 2, 2, 4
    return cfg


@pytest.mark.heavy
def test_probe_monitor_reads_every_property_on_held_out_episodes(reacher_ds):
    mon = ProbeMonitor(reacher_ds, every=2, frames=100)
    assert len(mon.rows) == 100
    # whole episodes in each split, every split present
    eps = reacher_ds.frames["episode"][mon.rows].numpy()
    test_eps, train_eps = set(eps[mon.splits["test"]]), set(eps[mon.splits["train"]])
    assert test_eps and train_eps and not test_eps & train_eps
    row = mon(PointJEPA(tiny_config("reacher")))
    assert set(row) == {"probe_joint angles (headings)", "probe_joint velocities", "probe_elbow position",
                        "probe_fingertip position"}
    assert all(np.isfinite(v) and v <= 1 for v in row.values())
    model = PointJEPA(tiny_config("reacher"))
    assert mon(model) == ProbeMonitor(reacher_ds, every=2, frames=100)(model)  # fixed frames and splits


def test_training_logs_probes_every_epoch(reacher_ds, tmp_path):
    row = train(_cfg(), reacher_ds.folder, tmp_path / "run", progress=False, monitor_pairs=0,
                monitor_probe=60)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4]
    assert all("probe_fingertip position" in r for r in log) and row == log[-1]


def test_init_from_may_change_the_sigreg_settings_and_keeps_the_weights(reacher_ds, tmp_path):
    train(_cfg(), reacher_ds.folder, tmp_path / "a", progress=False, monitor_pairs=0)
    cfg = _cfg()
    cfg.objective = dataclasses.replace(cfg.objective, sigreg_projections=128, sigreg_weight=0.5)
    train(cfg, reacher_ds.folder, tmp_path / "b", progress=False, monitor_pairs=0, max_steps=1,
          init_from=tmp_path / "a" / "model.json")
    cfg.objective = dataclasses.replace(cfg.objective, action_weight=3.0)  # not a SIGReg setting
    with pytest.raises(ValueError, match="configuration differs"):
        train(cfg, reacher_ds.folder, tmp_path / "c", progress=False, monitor_pairs=0, max_steps=1,
              init_from=tmp_path / "a" / "model.json")


def test_init_from_accepts_a_ground_plane_that_differs_in_the_last_bit(reacher_ds, tmp_path):
    # The ground plane is derived from the scene, and another MuJoCo build gave the Push-T plane's
    # offset as 3.2109675333145313 where the card said 3.210967533314531: the same model.
    plane = reacher_ds.ground_plane()
    cfg = _cfg()
    cfg.encoder = dataclasses.replace(cfg.encoder, ground=plane, min_height=0.0)
    train(cfg, reacher_ds.folder, tmp_path / "a", progress=False, monitor_pairs=0)
    nudged = tuple(np.nextafter(v, np.inf) if v else v for v in plane)
    assert nudged != plane
    cfg.encoder = dataclasses.replace(cfg.encoder, ground=nudged)
    train(cfg, reacher_ds.folder, tmp_path / "b", progress=False, monitor_pairs=0, max_steps=1,
          init_from=tmp_path / "a" / "model.json")
    cfg.encoder = dataclasses.replace(cfg.encoder, ground=tuple(v + 1e-3 for v in plane))
    with pytest.raises(ValueError, match="configuration differs"):
        train(cfg, reacher_ds.folder, tmp_path / "c", progress=False, monitor_pairs=0, max_steps=1,
              init_from=tmp_path / "a" / "model.json")


def test_sigreg_frames_give_the_statistic_in_place_of_the_windows(reacher_ds, monkeypatch):
    import torch

    import torchrl_pcjepa.models.jepa as jepa_module
    from torchrl_pcjepa.data.windows import TrainingWindows

    seen = []
    real = jepa_module.sigreg
    monkeypatch.setattr(jepa_module, "sigreg", lambda z, *a, **k: seen.append(z) or real(z, *a, **k))
    model = PointJEPA(tiny_config("reacher")).eval()  # no dropout: encodings repeat exactly
    windows = TrainingWindows(reacher_ds, 4, "train", batch_size=4)
    batch, extra = windows.sample(), windows.sample_frames(16)
    assert extra.shape == (16, reacher_ds.meta.num_rays, 3)
    model.loss(batch)
    model.loss(batch, extra)
    assert seen[0].shape == (4, 4, 32)  # per time step, over the 4 windows
    assert torch.equal(seen[1], model.encode(extra))  # the 16 frames alone
    # the frames come from the training episodes only
    val = TrainingWindows(reacher_ds, 4, "val", batch_size=4)
    episodes = reacher_ds.frames["episode"]
    assert not set(episodes[val.rows].tolist()) & set(episodes[windows.rows].tolist())


@pytest.mark.heavy
def test_training_with_sigreg_frames_resumes_exactly(reacher_ds, tmp_path):
    import torch

    cfg = _cfg()
    cfg.train.sigreg_frames = 8
    kw = {"progress": False, "monitor_pairs": 0}
    train(cfg, reacher_ds.folder, tmp_path / "whole", **kw)
    train(cfg, reacher_ds.folder, tmp_path / "cut", max_steps=2, **kw)
    train(cfg, reacher_ds.folder, tmp_path / "cut", resume=True, **kw)
    a = torch.load(tmp_path / "whole" / "trainer.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "trainer.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    cfg.train.sigreg_frames = 0
    train(cfg, reacher_ds.folder, tmp_path / "plain", **kw)
    c = torch.load(tmp_path / "plain" / "trainer.pt", weights_only=True)["model"]
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the frames changed what was learnt


@pytest.mark.heavy
def test_encoder_lr_scale_moves_the_encoder_at_its_own_rate_and_resumes_exactly(reacher_ds, tmp_path):
    import torch

    kw = {"progress": False, "monitor_pairs": 0}
    torch.manual_seed(_cfg().train.seed)
    start = PointJEPA(_cfg()).state_dict()  # the weights train() starts from at this seed
    moved = {}
    for scale in (1.0, 10.0):
        cfg = _cfg()
        cfg.train.encoder_lr_scale = scale
        train(cfg, reacher_ds.folder, tmp_path / f"s{scale}", **kw)
        saved = torch.load(tmp_path / f"s{scale}" / "trainer.pt", weights_only=True)
        moved[scale] = sum((saved["model"][k] - start[k]).abs().sum().item()
                           for k in start if k.startswith("encoder.") and start[k].is_floating_point())
    lrs = [g["lr"] for g in saved["optimizer"]["param_groups"]]
    assert len(lrs) == 2 and lrs[0] == pytest.approx(10 * lrs[1])
    assert moved[10.0] > 3 * moved[1.0]
    cfg = _cfg()
    cfg.train.encoder_lr_scale = 10.0
    train(cfg, reacher_ds.folder, tmp_path / "cut", max_steps=2, **kw)
    train(cfg, reacher_ds.folder, tmp_path / "cut", resume=True, **kw)
    b = torch.load(tmp_path / "cut" / "trainer.pt", weights_only=True)["model"]
    assert all(torch.equal(saved["model"][k], b[k]) for k in b)
    cfg.train.frozen_encoder = True
    with pytest.raises(ValueError, match="encoder_lr_scale"):
        train(cfg, reacher_ds.folder, tmp_path / "frozen", init_from=tmp_path / "cut" / "model.json", **kw)


@pytest.mark.heavy
def test_probe_on_reads_a_card_as_the_training_monitor_does(reacher_ds, tmp_path):
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    import torch

    from torchrl_pcjepa.models import load_world_model, save_world_model

    torch.manual_seed(0)
    card = save_world_model(tmp_path / "m", PointJEPA(_cfg()).eval(), [0.0, 0.0], [1.0, 1.0], step=1)
    script = Path(__file__).resolve().parents[1] / "scripts" / "probe_on.py"
    run = subprocess.run([sys.executable, str(script), str(card), "--data", str(reacher_ds.folder), "--frames", "200"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    printed = dict(re.findall(r"([a-z ()]+)=(-?[0-9.]+)", run.stdout.split(str(card), 1)[1]))
    expected = ProbeMonitor(reacher_ds, frames=200, seed=0)(load_world_model(card).model)
    assert {k.strip(): float(v) for k, v in printed.items()} == pytest.approx(
        {k[len("probe_"):]: round(v, 3) for k, v in expected.items()}, abs=1e-3)
