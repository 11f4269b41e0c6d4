import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import tiny_config
from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.train import train, warmup_cosine


@pytest.fixture(scope="module")
def reacher_ds(tmp_path_factory):
    return collect("reacher", 4, tmp_path_factory.mktemp("d") / "reacher", workers=2, max_steps=60,
                   progress=False)


def _cfg():
    cfg = tiny_config("reacher")
    cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = 2, 3, 4
    return cfg


def test_schedule_warms_up_then_decays_to_zero():
    f = warmup_cosine(1000, 0.01)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(505) == pytest.approx(0.5, abs=0.01) and f(999) < 1e-4


def test_training_logs_checkpoints_and_reloads(reacher_ds, tmp_path):
    row = train(_cfg(), reacher_ds.folder, tmp_path / "run", progress=False)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [3, 6] and row == log[-1]
    for key in ("val_pred", "latent_std_mean", "sigreg", "effective_rank", "train_pred"):
        assert key in row
    wm = load_world_model(tmp_path / "run" / "model.json")
    assert wm.scene == "reacher" and wm.card["step"] == 6
    assert wm.action_mean.shape == (2,)


def test_resume_continues_exactly_where_the_checkpoint_left(reacher_ds, tmp_path):
    train(_cfg(), reacher_ds.folder, tmp_path / "whole", progress=False)
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", max_steps=3, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(), reacher_ds.folder, tmp_path / "cut", progress=False)
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", resume=True, progress=False)
    a = torch.load(tmp_path / "whole" / "trainer.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "cut" / "trainer.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_dataset_of_another_scene_is_refused(reacher_ds, tmp_path):
    with pytest.raises(ValueError, match="recorded on scene 'reacher', not 'tworoom'"):
        train(tiny_config("tworoom"), reacher_ds.folder, tmp_path / "x", progress=False)


def test_two_gloo_processes_train_data_parallel(reacher_ds, tmp_path):
    tests = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": f"{tests}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_port", "29517", str(tests / "_ddp_train.py"), str(reacher_ds.folder),
                        str(tmp_path / "ddp")], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "rank 0 ok" in r.stdout and "rank 1 ok" in r.stdout
    assert load_world_model(tmp_path / "ddp" / "model.json").card["step"] == 4


def test_saved_models_normalise_with_statistics_of_their_own_weights(reacher_ds, tmp_path):
    from torchrl_pcjepa.data.windows import TrainingWindows

    train(_cfg(), reacher_ds.folder, tmp_path / "run", progress=False)
    model = load_world_model(tmp_path / "run" / "model.json").model
    batch = TrainingWindows(reacher_ds, 4, "train", 8, seed=5).sample()
    with torch.no_grad():
        eval_pred = float(model.loss(batch)["pred"])
        model.train()
        train_pred = float(model.loss(batch)["pred"])
    # BatchNorm's running averages after 6 steps still weigh their initial values by half; the
    # calibrated statistics put eval-mode latents on the scale the model was trained on.
    assert eval_pred == pytest.approx(train_pred, rel=0.5)
