import dataclasses
import json

import pytest
import torch
from torch import nn
from torchrl.envs.utils import check_env_specs

from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.models import CheckpointError, load_world_model, save_world_model
from torchrl_pcjepa.models.token_wm import (TokenWorldModel, block_causal_mask, fit_canonical_frame, load_backbone,
                                            register_backbone, token_preset)
from torchrl_pcjepa.planning import CEMConfig, LatentCEM, LatentEnv
from torchrl_pcjepa.train import train

_g = torch.Generator().manual_seed(0)
# Sensor-frame scans: a floor 1 m below the sensor and a box standing on it.
SCANS = torch.cat([torch.cat([torch.rand(4, 600, 2, generator=_g) * 3 - 1.5, torch.full((4, 600, 1), -1.0)], -1),
                   torch.rand(4, 200, 3, generator=_g) * torch.tensor([0.5, 0.5, 0.4]) + torch.tensor([0.2, 0.2, -1.0])],
                  1)


def _model(context=3, depth=1, scene="tworoom", seed=0):
    cfg = token_preset("cpu", scene)
    cfg.predictor = dataclasses.replace(cfg.predictor, context=context, depth=depth)
    cfg.train.window = context + 1
    torch.manual_seed(seed)
    wm = TokenWorldModel(fit_canonical_frame(cfg, SCANS)).eval()
    with torch.no_grad():  # an untrained readout predicts no change: give it one
        wm.head.weight.normal_(0, 0.1)
    return wm


def test_no_token_sees_a_later_frame():
    mask = block_causal_mask(3, 4)
    frame = torch.arange(3).repeat_interleave(4)
    assert torch.equal(mask, frame[:, None] >= frame[None, :])
    wm = _model()
    z, a = torch.randn(2, 3, wm.latent_dim), torch.randn(2, 3, 10)
    later = z.clone()
    later[:, 2] += 5  # change only the last frame's tokens
    with torch.no_grad():
        p, q = wm.predict(z, a), wm.predict(later, a)
    assert torch.allclose(p[:, :2], q[:, :2], atol=1e-5)  # earlier frames' predictions unchanged
    assert not torch.allclose(p[:, 2], q[:, 2])


def test_an_untrained_predictor_says_nothing_moves():
    cfg = fit_canonical_frame(token_preset("cpu", "tworoom"), SCANS)
    wm = TokenWorldModel(cfg).eval()
    z = wm.encode(SCANS[:2])
    assert torch.equal(wm.predict(z[:, None], torch.randn(2, 1, 10))[:, 0], z)


def test_tokens_ignore_point_order_and_an_empty_cell_is_zero():
    wm = _model()
    perm = torch.randperm(SCANS.shape[1])
    assert torch.equal(wm.encode(SCANS), wm.encode(SCANS[:, perm]))
    tokens = wm.encode(SCANS).reshape(4, wm.cfg.tokens.cells, -1)
    empty = tokens[..., 0] == 0
    assert empty.any() and (tokens[empty] == 0).all()


def test_plan_cost_is_the_terminal_cost_of_each_candidate_rollout():
    wm = _model(context=3)
    b, s, h = 3, 4, 2
    hist, acts = torch.randn(b, 3, wm.latent_dim), torch.randn(b, 3, 10)
    n = torch.tensor([[1], [3], [2]])
    plans, goal = torch.randn(b, s, h, 10), torch.randn(b, wm.latent_dim)
    with torch.no_grad():
        cost = wm.plan_cost(hist, acts, n, plans, goal)
        for i in range(b):
            k = int(n[i])
            for j in range(s):
                final = wm.rollout(hist[i:i + 1, :k], acts[i:i + 1, :k - 1], plans[i, j][None])[:, -1]
                assert cost[i, j] == pytest.approx(float(wm.goal_cost(final, goal[i])), rel=1e-4)


def test_a_token_model_plans_in_the_latent_env():
    wm = _model(context=1)
    env = LatentEnv(wm, torch.zeros(2), torch.ones(2))
    check_env_specs(env)
    td = env.initial_state(wm.encode(SCANS[0]), wm.encode(SCANS[1]))
    plan = LatentCEM(env, CEMConfig(samples=16, iterations=2, top_k=4))(td)["plan"]
    assert plan.shape == (5, 10) and torch.isfinite(plan).all()


def test_checkpoints_round_trip_and_name_their_kind(tmp_path):
    wm = _model()
    card = save_world_model(tmp_path / "vox", wm, [0.0, 0.0], [1.0, 1.0], step=1)
    body = json.loads(card.read_text())
    assert body["model"] == "vox-wm" and "workspace" not in body
    back = load_world_model(card).model
    z, a = torch.randn(2, 2, wm.latent_dim), torch.randn(2, 2, 10)
    assert torch.equal(back.predict(z, a), wm.predict(z, a))
    body["architecture"] = 7
    card.write_text(json.dumps(body))
    with pytest.raises(CheckpointError, match="does not match its card_sha256"):
        load_world_model(card)
    with pytest.raises(CheckpointError, match="vox-wm model of architecture 7"):
        load_world_model(card, trust=True)


def test_an_unfitted_grid_and_a_missing_backbone_are_refused():
    with pytest.raises(ValueError, match="fit_canonical_frame"):
        TokenWorldModel(token_preset("cpu", "tworoom"))
    with pytest.raises(ValueError, match="needs a backbone"):
        token_preset("cpu", "tworoom", "frozen-wm")
    with pytest.raises(ValueError, match="not available"):
        load_backbone("no_such_backbone_pkg:build")


def test_a_frozen_backbone_model_trains_only_its_predictor():
    register_backbone("tiny_backbone:build", lambda: nn.Sequential(nn.Linear(3, 8), nn.ReLU()))
    cfg = token_preset("cpu", "tworoom", "frozen-wm", backbone="tiny_backbone:build", backbone_features=8)
    wm = TokenWorldModel(fit_canonical_frame(cfg, SCANS))
    z = wm.encode(SCANS)
    assert z.shape == (4, cfg.tokens.cells * 192)
    assert not any(k.startswith("_frozen") or "backbone" in k for k in wm.state_dict())
    z.requires_grad_(False)
    loss = wm.loss({"latent": z.reshape(2, 2, -1), "action": torch.randn(2, 2, 10)})["loss"]
    loss.backward()
    assert wm.head.weight.grad is not None


def test_the_random_feature_backbone_loads_by_name_and_tokenises_scans():
    from torchrl_pcjepa.models.backbones import RandomPointFeatures

    net = load_backbone("torchrl_pcjepa.models.backbones:random_features")
    assert isinstance(net, RandomPointFeatures) and not list(net.parameters()) and not net.training
    register_backbone("torchrl_pcjepa.models.backbones:random_features", lambda: net)
    cfg = token_preset("cpu", "tworoom", "frozen-wm", backbone="torchrl_pcjepa.models.backbones:random_features",
                       backbone_features=64)
    wm = TokenWorldModel(fit_canonical_frame(cfg, SCANS))
    z = wm.encode(SCANS)
    assert z.shape == (4, cfg.tokens.cells * 192) and torch.isfinite(z).all() and z.abs().sum() > 0
    assert torch.equal(z, TokenWorldModel(fit_canonical_frame(cfg, SCANS)).encode(SCANS))
    with pytest.raises(ValueError, match="even number"):
        RandomPointFeatures(7)


@pytest.fixture(scope="module")
def tworoom_ds(tmp_path_factory):
    return collect("tworoom", 8, tmp_path_factory.mktemp("d") / "tworoom", workers=1, max_steps=40,
                   progress=False)


@pytest.mark.heavy
def test_vox_wm_trains_on_cached_grids_and_resumes(tworoom_ds, tmp_path):
    cfg = token_preset("cpu", "tworoom")
    cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = 2, 3, 8
    kw = {"progress": False, "monitor_pairs": 0, "token_cache": tmp_path / "grids"}
    train(cfg, tworoom_ds.folder, tmp_path / "cut", max_steps=3, **kw)
    chunks = sorted((tmp_path / "grids").glob("*.npy"))
    assert chunks and json.loads((tmp_path / "grids" / "key.json").read_text())["model"] == "vox-wm"
    stamp = [c.stat().st_mtime_ns for c in chunks]
    row = train(cfg, tworoom_ds.folder, tmp_path / "cut", resume=True, **kw)
    assert row["step"] == 6
    assert [c.stat().st_mtime_ns for c in chunks] == stamp  # the grids were computed once
    whole = train(cfg, tworoom_ds.folder, tmp_path / "whole", **kw)
    assert whole["val_pred"] == pytest.approx(row["val_pred"], rel=1e-5)
    wm = load_world_model(tmp_path / "cut" / "model.json")
    assert wm.model.cfg.tokens.fitted and wm.card["step"] == 6


def test_the_training_monitor_reads_a_token_model(tworoom_ds):
    from torchrl_pcjepa.data.windows import split_episodes
    from torchrl_pcjepa.monitor import PlanningMonitor

    wm = _model(context=1)
    _, val = split_episodes(len(tworoom_ds.meta.episodes))
    row = PlanningMonitor(tworoom_ds, val, pairs=2, sim_episodes=0, iterations=1)(wm, torch.zeros(2), torch.ones(2))
    assert all(torch.isfinite(torch.tensor(row[k])) for k in ("open_loop_error", "data_cost", "plan_cost"))


def test_a_target_head_serves_a_token_model(tworoom_ds, tmp_path):
    from torchrl_pcjepa.data.dataset import ranges_to_cloud
    from torchrl_pcjepa.models.target import TargetConfig, load_target_head
    from torchrl_pcjepa.train_goal import train_goal

    clouds = ranges_to_cloud(tworoom_ds.frames["ranges"][:64], tworoom_ds.directions())
    wm = TokenWorldModel(fit_canonical_frame(token_preset("cpu", "tworoom"), clouds)).eval()
    card = save_world_model(tmp_path / "vox", wm, tworoom_ds.meta.action_mean, tworoom_ds.meta.action_std)
    cfg = TargetConfig(head="mlp", epochs=2, batch_size=16, width=16, hidden=32, blocks=1)
    train_goal(card, tworoom_ds.folder, tmp_path / "head", cfg, val_pairs=16, progress=False)
    head = load_target_head(tmp_path / "head" / "head.json", load_world_model(card))
    assert head.latent_dim == wm.latent_dim


def test_the_train_command_builds_a_vox_wm_and_refuses_point_model_options(tworoom_ds, tmp_path):
    from torchrl_pcjepa.cli import main

    args = ["train", "--model", "vox-wm", "--data", str(tworoom_ds.folder), "--out", str(tmp_path / "run"),
            "--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "4", "--monitor-pairs", "0"]
    with pytest.raises(SystemExit, match="--fps-start"):
        main(args + ["--fps-start", "random"])
    with pytest.raises(SystemExit, match="--windows-per-clip"):
        main(args + ["--windows-per-clip", "2"])
    with pytest.raises(SystemExit, match="--rollout-steps"):
        main(args + ["--rollout-steps", "5"])
    assert main(args) in (0, None)
    assert load_world_model(tmp_path / "run" / "model.json").card["model"] == "vox-wm"
