"""Planning toward a commanded 3-D target: the heads, their training, the Transform, the evaluation."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from conftest import condition, tiny_config
from torchrl_pcjepa import make_env
from torchrl_pcjepa.evaluate import EvalConfig, evaluate
from torchrl_pcjepa.models import SCENE_GEOMETRY, PointJEPA, load_world_model, save_world_model
from torchrl_pcjepa.models.target import (TargetConfig, TargetHead, TargetHeadError, ema_copy, load_target_head,
                                          save_target_head)
from torchrl_pcjepa.planning import (CEMConfig, LatentEnv, LatentHistory, LatentMPC, TargetToLatent, make_planner,
                                     mpc_env)
from torchrl_pcjepa.train_goal import PairSampler, train_goal

SMALL = dict(width=32, hidden=64, blocks=1, bands=4)
TWOROOM = dict(centre=(4.29, 0.0, 0.29), scale=1.77)


def _head(kind="mlp", use_z=False, latent=32, scene="tworoom"):
    torch.manual_seed(0)
    geo = SCENE_GEOMETRY[scene]
    head = TargetHead(TargetConfig(head=kind, use_z=use_z, **SMALL), scene, latent, geo.centre, geo.scale)
    env = make_env(scene, seed=0)
    targets = torch.stack([env.reset()["target"] for _ in range(20)])
    head.set_statistics(torch.randn(50, latent), targets)
    return head.eval()


@pytest.fixture(scope="module")
def jepa():
    torch.manual_seed(0)
    return condition(PointJEPA(tiny_config("tworoom")).eval())


@pytest.fixture(scope="module")
def reacher_data(tmp_path_factory):
    from torchrl_pcjepa.data.collect import collect

    folder = tmp_path_factory.mktemp("target") / "reacher"
    collect("reacher", 8, folder, workers=2, max_steps=40, progress=False)
    return folder


@pytest.fixture(scope="module")
def reacher_ckpt(reacher_data):
    # Reacher: even an untrained encoder's latent follows the arm (Two-Room's agent is too small
    # for a tiny model's 32 balls to reach).
    torch.manual_seed(0)
    return save_world_model(reacher_data.parent / "model", PointJEPA(tiny_config("reacher")).eval(),
                            [0.0, 0.0], [1.0, 1.0])


@pytest.mark.parametrize("kind", ["mlp", "shortcut"])
def test_the_transform_passes_check_env_specs_and_holds_the_goal_for_the_episode(kind):
    head = _head(kind)
    env = TransformedEnv(make_env("tworoom", seed=0), TargetToLatent(head))
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    goals = td["goal_latent"]
    assert goals.shape == (3, 32) and torch.equal(goals[0], goals[-1]) and torch.equal(goals[0], td["next", "goal_latent"][-1])
    with torch.no_grad():
        noise = td["goal_noise"][0] if kind == "shortcut" else None
        assert torch.allclose(goals[0], head(td["goal_target"][0], noise=noise), atol=1e-6)


def test_a_z_conditioned_head_follows_the_current_latent_at_every_step(jepa):
    head = _head("mlp", use_z=True)
    policy = LatentMPC(make_planner("torchrl-cem", LatentEnv(jepa, torch.zeros(2), torch.ones(2)),
                                    CEMConfig(samples=8, iterations=1, top_k=2)))
    env = mpc_env(make_env("tworoom", seed=0), policy, TargetToLatent(head))
    torch.manual_seed(0)
    td = env.rollout(3, policy)  # TorchRL's own CEMPlanner, reading the goal the Transform wrote
    from torchrl_pcjepa.planning.window import newest

    z = newest(td["next", "latent_history"], td["next", "history_len"])
    with torch.no_grad():
        expected = head(td["goal_target"], z)
    assert torch.allclose(td["next", "goal_latent"], expected, atol=1e-5)
    moved = td[-1]["next"].clone().set("latent_history", td[-1]["next", "latent_history"] + 1)
    goal = env.transform[3]._step(td[-1], moved)["goal_latent"]  # another current latent, another goal
    assert not torch.allclose(goal, td["next", "goal_latent"][-1])
    with pytest.raises(KeyError, match="LatentHistory"):
        TransformedEnv(make_env("tworoom"), TargetToLatent(head)).reset()


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(4), "has 3 values"),
    (torch.tensor([4.0, float("nan"), 0.1]), "non-finite"),
    (torch.tensor([40.0, 0.0, 0.1]), "outside the tworoom workspace"),
])
def test_a_bad_target_is_refused_with_its_reason(bad, match):
    with pytest.raises(ValueError, match=match):
        _head()(bad)


def test_pairs_stay_inside_one_episode_at_the_offsets_asked_for():
    bounds = torch.tensor([[0, 8], [8, 30], [38, 3]])  # the last one is too short for any pair
    i, j = PairSampler(bounds, 5, 25, torch.Generator().manual_seed(0)).sample(5000)
    episode = lambda r: torch.bucketize(r, torch.tensor([8, 38]), right=True)  # noqa: E731
    gap = (j - i).abs()
    assert torch.equal(episode(i), episode(j)) and (gap >= 5).all() and (gap <= 25).all()
    assert (j < i).any() and (j > i).any() and not (i >= 38).any()
    with pytest.raises(ValueError, match="no episode has more than 5 frames"):
        PairSampler(torch.tensor([[0, 5]]), 5, 25, torch.Generator())


def test_every_step_the_shortcut_teacher_takes_is_one_its_student_learns():
    """Self-consistency learns a step of 2d from two teacher steps of d; the chain is anchored only
    if the finest d the teacher takes is trained by flow matching. With flow matching at step 0
    instead, the finest step was never trained and one-step samples of a Two-Room head trained on
    100 episodes landed farther from the goal latent than the current latent (val_ratio 3.7)."""
    head = _head("shortcut")
    cfg = head.cfg
    taught, queried = set(), set()
    velocity = head.net.velocity

    def record(x, t, d, cond):
        (taught if torch.is_grad_enabled() else queried).update(d.tolist())
        return velocity(x, t, d, cond)

    head.net.velocity = record
    ema = ema_copy(head, 0.9)
    ema.module.velocity = record
    pos = torch.tensor([4.0, 0.0, 0.1]).expand(256, 3)
    head.train().loss(pos, torch.randn(256, 32), None, ema)
    assert queried == {0.5 ** k for k in range(1, cfg.max_doublings + 1)}
    assert queried <= taught and min(taught) == 0.5 ** cfg.max_doublings and 1.0 in taught


@pytest.mark.slow  # 1,500 training steps: about 30 s on a quiet 2-core machine
def test_the_shortcut_samples_one_of_the_latents_a_target_shares():
    # Two latents share every target (Cube: the arm is free at the goal); the one-step sample must
    # land on one of them, not on their average, and reach both.
    torch.manual_seed(0)
    cfg = TargetConfig(head="shortcut", width=64, hidden=128, blocks=2, bands=4, ema=0.99, lr=1e-3, max_doublings=3)
    head = TargetHead(cfg, "tworoom", 2, **TWOROOM)
    modes = torch.tensor([[1.0, 1.0], [-1.0, -1.0]])

    def batch(n):
        target = torch.tensor([4.0, 0.0, 0.1]) + 0.2 * torch.rand(n, 3)
        return target, modes[torch.randint(0, 2, (n,))] + 0.05 * torch.randn(n, 2)

    head.set_statistics(*reversed(batch(4096)))
    ema, opt = ema_copy(head, cfg.ema), torch.optim.AdamW(head.net.parameters(), lr=cfg.lr)
    for _ in range(1500):
        loss = head.loss(*batch(256), None, ema)
        opt.zero_grad()
        loss.backward()
        opt.step()
        ema.update_parameters(head.net)
    head.net.load_state_dict(ema.module.state_dict())
    with torch.no_grad():
        samples = head.eval()(batch(500)[0], noise=torch.randn(500, 2))
    nearest = torch.cdist(samples, modes).min(-1)
    assert (nearest.values < 0.3).float().mean() > 0.75  # the barycentre (0, 0) is 1.41 from both
    share = (nearest.indices == 0).float().mean()
    assert 0.3 < share < 0.7


@pytest.mark.heavy
@pytest.mark.parametrize("kind, use_z", [("mlp", True), ("shortcut", False)])
def test_train_goal_learns_resumes_and_serves_only_its_world_model(reacher_data, reacher_ckpt, tmp_path, kind, use_z):
    cfg = TargetConfig(head=kind, use_z=use_z, epochs=8, batch_size=16, ema=0.9, lr=3e-3, **SMALL)
    best = train_goal(reacher_ckpt, reacher_data, tmp_path / "run", cfg, progress=False)
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == list(range(1, 9)) and best["val_mse"] == min(r["val_mse"] for r in log)
    if use_z:  # the trained head lands nearer the true goal latent than the current latent is
        assert best["val_ratio"] < 1 and best["val_closer"] > 0.5
    with pytest.raises(FileExistsError, match="--resume"):
        train_goal(reacher_ckpt, reacher_data, tmp_path / "run", cfg, progress=False)
    again = train_goal(reacher_ckpt, reacher_data, tmp_path / "run", cfg, resume=True, progress=False)
    assert again == best and len((tmp_path / "run" / "log.jsonl").read_text().splitlines()) == 8

    wm = load_world_model(reacher_ckpt)
    head = load_target_head(tmp_path / "run" / "head.json", wm)
    assert head.cfg.head == kind and head.world_model_sha256 == wm.card["weights_sha256"]
    if kind == "shortcut":  # the step diagnostic integrates the head at every step size it learnt
        script = Path(__file__).resolve().parents[1] / "scripts" / "shortcut_steps.py"
        run = subprocess.run([sys.executable, str(script), str(tmp_path / "run" / "head.json"), "--data",
                              str(reacher_data), "--frames", "16"], capture_output=True, text=True,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert run.returncode == 0, run.stderr
        steps = [line.split(" | ")[0] for line in run.stdout.splitlines() if " × 1/" in line]
        assert steps == [f"| {2 ** k} × 1/{2 ** k}" for k in range(cfg.max_doublings + 1)]
    torch.manual_seed(1)
    other = save_world_model(tmp_path / "other", PointJEPA(tiny_config("reacher")), [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(TargetHeadError, match="pcjepa train-goal"):
        load_target_head(tmp_path / "run" / "head.json", load_world_model(other))
    with pytest.raises(TargetHeadError, match="pcjepa train-goal"):
        evaluate(reacher_data, EvalConfig(seeds=(1,), episodes=1, goal="target",
                                          goal_ckpt=str(tmp_path / "run" / "head.json")), ckpt=other)


def test_eval_plans_toward_the_target_on_the_goal_cloud_lists(reacher_data, reacher_ckpt, tmp_path):
    head = _head("mlp", scene="reacher")
    head.world_model_sha256 = load_world_model(reacher_ckpt).card["weights_sha256"]
    card = save_target_head(tmp_path / "head", head)
    small = dict(seeds=(1,), episodes=2, budget=25)
    target = evaluate(reacher_data, EvalConfig(goal="target", goal_ckpt=str(card), **small), ckpt=reacher_ckpt,
                      out=tmp_path / "target", progress=False)
    cloud = evaluate(reacher_data, EvalConfig(**small), ckpt=reacher_ckpt, out=tmp_path / "cloud", progress=False)
    assert target["identity"]["tasks_sha256"] == cloud["identity"]["tasks_sha256"]  # paired lists
    assert "goal_weights_sha256" in target["identity"] and "goal_weights_sha256" not in cloud["identity"]
    with pytest.raises(ValueError, match="--goal-ckpt"):
        EvalConfig(goal="target")


def test_a_damaged_head_is_refused(tmp_path):
    card = save_target_head(tmp_path / "head", _head())
    weights = card.with_suffix(".safetensors")
    weights.write_bytes(weights.read_bytes()[:-10])
    with pytest.raises(TargetHeadError, match="SHA-256"):
        load_target_head(card)
    card.write_text("{")
    with pytest.raises(TargetHeadError, match="truncated"):
        load_target_head(card)


def test_the_seed_fixes_the_heads_initial_weights(reacher_data, reacher_ckpt, tmp_path):
    cfg = TargetConfig(epochs=1, batch_size=16, seed=3, **SMALL)
    runs = [train_goal(reacher_ckpt, reacher_data, tmp_path / name, cfg, cache=tmp_path / "cache", progress=False)
            for name in ("a", "b")]
    assert runs[0]["val_mse"] == runs[1]["val_mse"]
    assert (tmp_path / "a" / "head.safetensors").read_bytes() == (tmp_path / "b" / "head.safetensors").read_bytes()


def test_a_bad_trainer_state_or_a_non_finite_loss_is_one_clear_error(reacher_data, reacher_ckpt, tmp_path, monkeypatch):
    cfg = TargetConfig(epochs=1, batch_size=16, **SMALL)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "trainer.pt").write_bytes(b"not a trainer state")
    with pytest.raises(ValueError, match="trainer.pt is not a readable trainer state"):
        train_goal(reacher_ckpt, reacher_data, tmp_path / "run", cfg, resume=True, cache=tmp_path / "c",
                   progress=False)
    monkeypatch.setattr(TargetHead, "loss", lambda self, *a, **k: torch.tensor(float("nan"), requires_grad=True))
    with pytest.raises(FloatingPointError, match="training loss is nan in epoch 1"):
        train_goal(reacher_ckpt, reacher_data, tmp_path / "nan", cfg, cache=tmp_path / "c", progress=False)
    assert not (tmp_path / "nan" / "head.json").exists()
