import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import numpy as np

from conftest import condition, tiny_config
from torchrl_pcjepa.data.dataset import ranges_to_cloud
from torchrl_pcjepa.data.windows import WindowSampler, aligned_rows
from torchrl_pcjepa.models import PointJEPA, load_world_model
from torchrl_pcjepa.monitor import PlanningMonitor
from torchrl_pcjepa.train import train, warmup_cosine


def _cfg():
    cfg = tiny_config("reacher")
    cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = 2, 3, 4
    return cfg


def test_schedule_warms_up_then_decays_to_zero():
    f = warmup_cosine(1000, 0.01)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(505) == pytest.approx(0.5, abs=0.01) and f(999) < 1e-4


@pytest.mark.heavy
def test_training_logs_checkpoints_and_reloads(reacher_ds, tmp_path):
    row = train(_cfg(), reacher_ds.folder, tmp_path / "run", progress=False, monitor_pairs=4,
                monitor_episodes=1)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [3, 6] and row == log[-1]
    for key in ("val_pred", "latent_std_mean", "sigreg", "effective_rank", "train_pred"):
        assert key in row
    for key in ("open_loop_error", "data_cost", "plan_cost", "plan_below_data", "action_spread", "success"):
        assert key in row and np.isfinite(row[key])
    wm = load_world_model(tmp_path / "run" / "model.json")
    assert wm.scene == "reacher" and wm.card["step"] == 6
    assert wm.action_mean.shape == (2,)
    best = load_world_model(tmp_path / "run" / "best.json").card
    chosen = max(log, key=lambda r: (r["success"], -r["open_loop_error"]))
    assert best["step"] == chosen["step"] and best["planning"]["success"] == chosen["success"]


def test_action_spread_reads_zero_for_a_predictor_that_ignores_the_actions(reacher_ds):
    # A model can reach low losses while its predictor leaves the actions no say (a shrunken
    # Point-Delta-JEPA did); then CEM has nothing to choose between, and the monitor must say so.
    monitor = PlanningMonitor(reacher_ds, [0, 1], pairs=3, sim_episodes=0, iterations=1)
    mean, std = torch.zeros(2), torch.ones(2)
    jepa = PointJEPA(tiny_config("reacher")).eval()  # zero-initialised AdaLN: actions change nothing
    assert monitor(jepa, mean, std)["action_spread"] == 0.0
    row = monitor(condition(jepa), mean, std)
    assert row["action_spread"] > 1e-3
    assert monitor(jepa, mean, std)["action_spread"] == row["action_spread"]  # the same draws each call


@pytest.mark.heavy
def test_resume_continues_exactly_where_the_checkpoint_left(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "whole", **kw)
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", max_steps=3, **kw)
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(), reacher_ds.folder, tmp_path / "cut", **kw)
    log = tmp_path / "cut" / "log.jsonl"
    # Killed after logging a step its checkpoint never saved, then mid-way through the next line.
    log.write_text(log.read_text() + json.dumps({"step": 4, "epoch": 99}) + "\n" + '{"step": 5, "ep')
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", resume=True, **kw)
    a = torch.load(tmp_path / "whole" / "trainer.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "trainer.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = lambda run: [json.loads(x)["step"] for x in (tmp_path / run / "log.jsonl").read_text().splitlines()]  # noqa: E731
    assert steps("cut") == steps("whole") and 99 not in [json.loads(x)["epoch"] for x in log.read_text().splitlines()]


def test_a_run_saved_before_a_setting_existed_resumes_with_its_default(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "old", max_steps=3, **kw)
    state = torch.load(tmp_path / "old" / "trainer.pt", weights_only=True)
    del state["config"]["train"]["fps_start"]  # as a trainer.pt written before the option
    torch.save(state, tmp_path / "old" / "trainer.pt")
    assert train(_cfg(), reacher_ds.folder, tmp_path / "old", resume=True, **kw)["step"] == 6
    other = _cfg()
    other.train.fps_start = "random"
    with pytest.raises(ValueError, match="another configuration"):
        train(other, reacher_ds.folder, tmp_path / "old", resume=True, **kw)


def test_a_dataset_of_another_scene_is_refused(reacher_ds, tmp_path):
    with pytest.raises(ValueError, match="recorded on scene 'reacher', not 'tworoom'"):
        train(tiny_config("tworoom"), reacher_ds.folder, tmp_path / "x", progress=False)


@pytest.mark.heavy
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

    train(_cfg(), reacher_ds.folder, tmp_path / "run", progress=False, monitor_pairs=0)
    model = load_world_model(tmp_path / "run" / "model.json").model
    batch = TrainingWindows(reacher_ds, 4, "train", 8, seed=5).sample()
    with torch.no_grad():
        eval_pred = float(model.loss(batch)["pred"])
        model.train()
        train_pred = float(model.loss(batch)["pred"])
    # BatchNorm's running averages after 6 steps still weigh their initial values by half; the
    # calibrated statistics put eval-mode latents on the scale the model was trained on.
    assert eval_pred == pytest.approx(train_pred, rel=0.5)


class _Payload:
    """Unpickling this runs a command: what a hostile trainer.pt would carry."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_trainer_state_carrying_code_is_refused_unrun(reacher_ds, tmp_path):
    run = tmp_path / "run"
    train(_cfg(), reacher_ds.folder, run, max_steps=3, progress=False, monitor_pairs=0)
    marker = tmp_path / "pwned"
    torch.save({"model": _Payload(marker)}, run / "trainer.pt")
    with pytest.raises(ValueError, match="trainer.pt is not a trainer state"):
        train(_cfg(), reacher_ds.folder, run, resume=True, progress=False, monitor_pairs=0)
    assert not marker.exists()


@pytest.mark.heavy
def test_init_from_starts_from_saved_weights_with_a_fresh_schedule(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "a", **kw)
    saved = load_world_model(tmp_path / "a" / "model.json").model.state_dict()
    cfg = _cfg()
    cfg.train.lr = 0.0  # the weights stay where they were loaded
    # --resume on a folder without trainer state starts the continuation (as reproduce.sh runs it)
    for run, resume in (("b", False), ("b-resumed", True)):
        train(cfg, reacher_ds.folder, tmp_path / run, init_from=tmp_path / "a" / "model.json", max_steps=1,
              resume=resume, **kw)
        state = torch.load(tmp_path / run / "trainer.pt", weights_only=True)
        assert state["step"] == 1 and state["scheduler"]["last_epoch"] == 1
        assert all(torch.equal(state["model"][k], v) for k, v in saved.items() if "running" not in k
                   and "num_batches" not in k)
    other = tiny_config("reacher")
    other.encoder.depth = 2
    with pytest.raises(ValueError, match="configuration differs"):
        train(other, reacher_ds.folder, tmp_path / "c", init_from=tmp_path / "a" / "model.json", **kw)


@pytest.mark.heavy
def test_encoder_from_starts_a_delta_jepa_in_a_lewm_latent_space(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "lewm", **kw)
    lewm = load_world_model(tmp_path / "lewm" / "model.json").model.eval()
    cfg = tiny_config("reacher", "point-delta-jepa")
    cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size, cfg.train.lr = 1, 1, 4, 0.0
    train(cfg, reacher_ds.folder, tmp_path / "pdj", encoder_from=tmp_path / "lewm" / "model.json", **kw)
    pdj = load_world_model(tmp_path / "pdj" / "model.json")
    assert pdj.card["model"] == "point-delta-jepa"
    assert pdj.model.decoder is not None and pdj.model.context == 5
    # the loaded encoder and projector compute the LeWM's latents (a step at lr 0 moves only the
    # projector's BatchNorm statistics, which are put back)
    state = pdj.model.state_dict()
    state.update({k: v for k, v in lewm.state_dict().items() if k.startswith("projector.") and
                  ("running" in k or "num_batches" in k)})
    pdj.model.load_state_dict(state)
    clouds = torch.as_tensor(ranges_to_cloud(reacher_ds.frames["ranges"][[0, 7]], reacher_ds.directions()))
    with torch.no_grad():
        assert torch.allclose(pdj.model.eval().encode(clouds), lewm.encode(clouds), atol=1e-5)
    # a predictor stage on the loaded encoder: its cached latents are the LeWM's
    cfg.train.frozen_encoder = True
    train(cfg, reacher_ds.folder, tmp_path / "stage", encoder_from=tmp_path / "lewm" / "model.json", **kw)
    stage = load_world_model(tmp_path / "stage" / "model.json").model.eval()
    with torch.no_grad():
        assert torch.allclose(stage.encode(clouds), lewm.encode(clouds), atol=1e-5)
    cfg.train.frozen_encoder = False
    wider = tiny_config("reacher", "point-delta-jepa")
    wider.encoder.width = 48
    with pytest.raises(ValueError, match="encoder differs"):
        train(wider, reacher_ds.folder, tmp_path / "w", encoder_from=tmp_path / "lewm" / "model.json", **kw)
    with pytest.raises(ValueError, match="name one"):
        train(cfg, reacher_ds.folder, tmp_path / "both", encoder_from=tmp_path / "lewm" / "model.json",
              init_from=tmp_path / "lewm" / "model.json", **kw)


def test_a_frozen_encoder_stage_can_deepen_the_loaded_predictor_from_its_function(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "a", **kw)
    first = load_world_model(tmp_path / "a" / "model.json").model.eval()
    cfg = _cfg()
    cfg.predictor.depth += 2
    with pytest.raises(ValueError, match="deepen the predictor"):  # end to end, the loaded encoder would move
        train(cfg, reacher_ds.folder, tmp_path / "e2e", init_from=tmp_path / "a" / "model.json", **kw)
    cfg.train.frozen_encoder, cfg.train.lr = True, 0.0
    train(cfg, reacher_ds.folder, tmp_path / "b", init_from=tmp_path / "a" / "model.json", max_steps=1, **kw)
    deep = load_world_model(tmp_path / "b" / "model.json")
    assert deep.card["config"]["predictor"]["depth"] == first.cfg.predictor.depth + 2
    # the added blocks start as the identity: the deeper predictor computes the loaded one's function
    # (a step at lr 0 moves only the BatchNorm statistics, which are put back)
    state = deep.model.state_dict()
    state.update({k: v for k, v in first.state_dict().items() if "running" in k or "num_batches" in k})
    deep.model.load_state_dict(state)
    z, a = torch.randn(3, first.context, first.latent_dim), torch.randn(3, first.context, 10)
    with torch.no_grad():
        assert torch.allclose(deep.model.eval().predict(z, a), first.predict(z, a), atol=1e-6)
    cfg.predictor.depth -= 1  # shallower than the loaded predictor: its trained blocks would be dropped
    with pytest.raises(ValueError, match="configuration differs"):
        train(cfg, reacher_ds.folder, tmp_path / "c", init_from=tmp_path / "b" / "model.json", **kw)


def test_the_schedule_can_outlast_the_run(reacher_ds, tmp_path):
    cfg = _cfg()
    cfg.train.schedule_epochs = 4  # 12 scheduled steps, 6 run: the rate is still at half at the end
    row = train(cfg, reacher_ds.folder, tmp_path / "run", progress=False, monitor_pairs=0)
    assert row["lr"] == pytest.approx(cfg.train.lr * warmup_cosine(12, cfg.train.warmup)(6), rel=1e-6)
    cfg.train.schedule_epochs = 1
    with pytest.raises(ValueError, match="shorter than the 2 epochs"):
        train(cfg, reacher_ds.folder, tmp_path / "bad", progress=False, monitor_pairs=0)


@pytest.mark.heavy
def test_a_run_killed_before_its_first_trainer_state_restarts(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "whole", **kw)
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", max_steps=3, **kw)
    (tmp_path / "cut" / "trainer.pt").unlink()  # killed between model.json and trainer.pt
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", **kw)  # the same command starts it over
    (tmp_path / "cut" / "trainer.pt").unlink()
    train(_cfg(), reacher_ds.folder, tmp_path / "cut", resume=True, **kw)  # and so does --resume
    a = torch.load(tmp_path / "whole" / "trainer.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "trainer.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "cut" / "log.jsonl").read_text().count("\n") == 2  # the restart's rows only


def test_a_run_on_clips_trains_and_its_card_records_them(reacher_ds, tmp_path):
    cfg = _cfg()
    cfg.train.windows_per_clip = 2  # 4 windows a step from 2 clips of 5 model steps
    row = train(cfg, reacher_ds.folder, tmp_path / "run", progress=False, monitor_pairs=0)
    assert row["step"] == 6 and np.isfinite(row["train_loss"]) and np.isfinite(row["val_pred"])
    card = load_world_model(tmp_path / "run" / "model.json").card
    assert card["config"]["train"]["windows_per_clip"] == 2
    cfg.train.windows_per_clip = 3
    with pytest.raises(ValueError, match="multiple of windows_per_clip"):
        train(cfg, reacher_ds.folder, tmp_path / "odd", progress=False, monitor_pairs=0)


@pytest.mark.heavy
def test_a_frozen_encoder_stage_trains_only_the_predictor_on_aligned_latents(reacher_ds, tmp_path):
    kw = {"progress": False, "monitor_pairs": 0}
    train(_cfg(), reacher_ds.folder, tmp_path / "a", **kw)
    first = load_world_model(tmp_path / "a" / "model.json").model
    cfg = _cfg()
    cfg.train.frozen_encoder = True
    with pytest.raises(ValueError, match="--init-from"):
        train(cfg, reacher_ds.folder, tmp_path / "none", **kw)
    row = train(cfg, reacher_ds.folder, tmp_path / "b", init_from=tmp_path / "a" / "model.json", **kw)
    assert row["step"] == 6 and np.isfinite(row["val_pred"]) and "val_sigreg" not in row
    second = load_world_model(tmp_path / "b" / "model.json")
    assert second.card["config"]["train"]["frozen_encoder"] is True
    before, after = first.state_dict(), second.model.state_dict()
    frozen = [k for k in before if k.startswith(("encoder.", "projector."))]
    # the encoder and its projector's normalisation are the loaded ones, bit for bit
    assert frozen and all(torch.equal(before[k], after[k]) for k in frozen)
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("predictor."))
    # the latents trained on are those planning computes: the cache holds the eval-mode encoding
    clouds = ranges_to_cloud(reacher_ds.frames["ranges"][:1], reacher_ds.directions())
    cached = np.load(sorted((tmp_path / "b" / "latents").glob("*.npy"))[0])[0]
    with torch.no_grad():
        assert np.allclose(cached, second.model.encode(clouds)[0].numpy(), atol=1e-5)
    cfg.train.windows_per_clip = 2
    with pytest.raises(ValueError, match="windows_per_clip 1"):
        train(cfg, reacher_ds.folder, tmp_path / "clips", init_from=tmp_path / "a" / "model.json", **kw)
    # the stage can also train on the predictor's own open-loop rollouts, logged beside the one-step term
    cfg.train.windows_per_clip, cfg.train.rollout_steps = 1, 5
    row = train(cfg, reacher_ds.folder, tmp_path / "roll", init_from=tmp_path / "a" / "model.json", **kw)
    assert np.isfinite(row["train_rollout"]) and np.isfinite(row["val_rollout"])
    assert row["train_loss"] == pytest.approx(row["train_pred"] + row["train_rollout"], rel=1e-5)
    assert load_world_model(tmp_path / "roll" / "model.json").card["config"]["train"]["rollout_steps"] == 5
    end_to_end = _cfg()
    end_to_end.train.rollout_steps = 5
    with pytest.raises(ValueError, match="rollout_steps trains the predictor stage"):
        train(end_to_end, reacher_ds.folder, tmp_path / "e2e", **kw)


def test_the_rollout_term_scores_the_predictor_on_its_own_outputs():
    # Planning feeds the predictor its own predictions; the term must too, from a history of 1 to
    # the context's latents, not the teacher-forced frames after it.
    cfg = tiny_config("reacher")
    cfg.train.rollout_steps = 4
    jepa = PointJEPA(cfg).eval()
    ctx, d, a_dim = jepa.context, cfg.encoder.latent, cfg.predictor.action_dim
    g = torch.Generator().manual_seed(0)
    z, a = torch.randn(3, ctx + 4, d, generator=g), torch.randn(3, ctx + 4, a_dim, generator=g)

    def seed_drawing(n):  # a global seed under which the term draws a history of n latents
        return next(s for s in range(100) if int(torch.randint(1, ctx + 1, (), generator=torch.manual_seed(s))) == n)

    with torch.no_grad():
        for n in range(1, ctx + 1):
            expected = torch.nn.functional.mse_loss(
                jepa.rollout(z[:, ctx - n:ctx], a[:, ctx - n:ctx - 1], a[:, ctx - 1:-1]), z[:, ctx:])
            torch.manual_seed(seed_drawing(n))
            assert float(jepa.rollout_loss(z, a)) == pytest.approx(float(expected), rel=1e-6)
    with pytest.raises(ValueError, match="needs windows of"):
        jepa.rollout_loss(z[:, :ctx + 2], a[:, :ctx + 2])


def test_aligned_windows_start_on_multiples_of_the_frameskip(reacher_ds):
    sampler = WindowSampler(reacher_ds.episode_bounds, torch.arange(4), steps=4, aligned=True,
                            generator=torch.Generator().manual_seed(0))
    rows = sampler.sample(None, 4 * 400)[0]
    steps = reacher_ds.frames["step"][rows]
    assert (steps % 5 == 0).all()
    assert set(rows.tolist()) <= set(aligned_rows(reacher_ds).tolist())
    # every aligned start that fits is drawn, and only those
    full = WindowSampler(reacher_ds.episode_bounds, torch.arange(4), steps=4)
    assert len(sampler) == sum((n + 4) // 5 for n in full.num_starts.tolist())
