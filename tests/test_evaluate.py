import json

import numpy as np
import pytest

from conftest import tiny_config
from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.evaluate import EvalConfig, evaluate, start_goal_pairs
from torchrl_pcjepa.models import PointJEPA, save_world_model


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return collect("reacher", 3, tmp_path_factory.mktemp("d") / "r", workers=2, max_steps=60, progress=False)


@pytest.mark.heavy
def test_start_goal_lists_are_fixed_per_seed_and_25_steps_apart(ds):
    a, b = start_goal_pairs(ds, 0, 20), start_goal_pairs(ds, 0, 20)
    assert np.array_equal(a, b) and not np.array_equal(a, start_goal_pairs(ds, 1, 20))
    ep = ds.frames["episode"]
    assert (ep[a[:, 0]] == ep[a[:, 1]]).all() and (a[:, 1] - a[:, 0] == 25).all()


def test_random_baseline_writes_results(ds, tmp_path):
    s = evaluate(ds.folder, EvalConfig(seeds=tuple(range(2)), episodes=4, policy="random"), out=tmp_path / "e",
                 progress=False)
    assert len(s["per_seed"]) == 2 and s["episodes"] == 8 and 0 <= s["mean"] <= 100
    assert json.loads((tmp_path / "e" / "results.json").read_text())["per_seed"] == s["per_seed"]
    assert (tmp_path / "e" / "results.csv").read_text().startswith("seed,success_percent")
    assert (tmp_path / "e" / "success.png").read_bytes()[:4] == b"\x89PNG"
    again = evaluate(ds.folder, EvalConfig(seeds=tuple(range(2)), episodes=4, policy="random"), progress=False)
    assert again["per_seed"] == s["per_seed"]
    from envs import make_scene

    scene, states = make_scene("reacher"), ds.frames["state"].numpy()
    solved = [scene.success(states[a], states[b]) for seed in (0, 1) for a, b in start_goal_pairs(ds, seed, 4)]
    assert s["solved_at_start_percent"] == pytest.approx(100 * np.mean(solved))


def test_mpc_protocol_runs_with_a_checkpoint(ds, tmp_path):
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(),
                            ds.meta.action_mean, ds.meta.action_std)
    s = evaluate(ds.folder, EvalConfig(seeds=tuple(range(1)), episodes=1), ckpt=card, progress=False)
    assert s["episodes"] == 1 and s["solve_seconds_mean"] > 0


@pytest.mark.heavy
def test_an_mpc_episode_depends_only_on_its_seed(ds):
    import torch

    from torchrl_pcjepa import make_env
    from torchrl_pcjepa.evaluate import mpc_policy, play_episode

    cfg = EvalConfig()
    torch.manual_seed(0)
    model = PointJEPA(tiny_config("reacher")).eval()
    env, policy = mpc_policy(make_env("reacher", max_episode_steps=10 * cfg.budget), model,
                             torch.tensor(ds.meta.action_mean), torch.tensor(ds.meta.action_std), cfg)
    (s, g), (s2, g2) = start_goal_pairs(ds, 0, 2)
    states = ds.frames["state"].numpy()

    def episode(start, goal, seed):
        ok, times = play_episode(env, policy, cfg, states[start], states[goal], seed)
        return ok, times, env.base_env.scene.get_state().copy()

    first = episode(s, g, 7)
    episode(s2, g2, 3)  # another episode in between, as in an evaluation worker
    again = episode(s, g, 7)
    assert first[0] == again[0] and np.array_equal(first[2], again[2])
    assert len(first[1]) == len(again[1]) and 1 <= len(first[1]) <= cfg.budget // 25  # a solve per 5 blocks


@pytest.mark.heavy
def test_batched_episodes_plan_exactly_what_they_plan_alone(ds, tmp_path):
    import torch

    from torchrl_pcjepa import make_env
    from torchrl_pcjepa.evaluate import mpc_policy, play_episode, play_episodes
    from torchrl_pcjepa.planning import mpc_env

    cfg = EvalConfig()
    torch.manual_seed(0)
    model = PointJEPA(tiny_config("reacher")).eval()
    mean, std = torch.tensor(ds.meta.action_mean), torch.tensor(ds.meta.action_std)
    env, policy = mpc_policy(make_env("reacher", max_episode_steps=10 * cfg.budget), model, mean, std, cfg)
    envs = [env] + [mpc_env(make_env("reacher", max_episode_steps=10 * cfg.budget), policy) for _ in range(2)]
    states = ds.frames["state"].numpy()
    (s0, g0), (s1, _), (s2, g2) = start_goal_pairs(ds, 0, 3)
    # The middle episode starts at its goal: it succeeds at its first step and leaves the batch,
    # while the other two keep planning from their own generators.
    starts, goals, seeds = [states[s0], states[s1], states[s2]], [states[g0], states[s1], states[g2]], [11, 12, 13]
    alone = []
    for start, goal, seed in zip(starts, goals, seeds):
        ok, times = play_episode(env, policy, cfg, start, goal, seed)
        alone.append((ok, len(times), env.base_env.scene.get_state().copy()))
    together = play_episodes(envs, policy, cfg, starts, goals, seeds)
    assert [ok for ok, _ in together] == [ok for ok, _, _ in alone] and together[1][0]
    assert [len(t) for _, t in together] == [n for _, n, _ in alone]
    for e, (ok, _, state) in zip(envs, alone):
        if not ok:
            np.testing.assert_array_equal(e.base_env.scene.get_state(), state)

    card = save_world_model(tmp_path / "m", model, ds.meta.action_mean, ds.meta.action_std)
    run = EvalConfig(seeds=(0,), episodes=3)
    one = evaluate(ds.folder, run, ckpt=card, out=tmp_path / "one", progress=False)
    three = evaluate(ds.folder, run, ckpt=card, out=tmp_path / "three", progress=False, batch=3)
    assert one["per_seed"] == three["per_seed"] and three["episodes"] == 3


def test_batched_evaluation_is_refused_where_it_would_change_the_plans(ds, tmp_path):
    import torch

    from torchrl_pcjepa.planning import CEMConfig, LatentCEM, LatentEnv

    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(),
                            ds.meta.action_mean, ds.meta.action_std)
    with pytest.raises(ValueError, match="torchrl-cem planner draws from torch's global generator"):
        evaluate(ds.folder, EvalConfig(episodes=2, planner="torchrl-cem"), ckpt=card, progress=False, batch=2)
    with pytest.raises(ValueError, match="at least 1"):
        evaluate(ds.folder, EvalConfig(episodes=2), ckpt=card, progress=False, batch=0)
    model = PointJEPA(tiny_config("reacher")).eval()
    latent = LatentEnv(model, torch.zeros(2), torch.ones(2))
    planner = LatentCEM(latent, CEMConfig(samples=8, iterations=1, top_k=2))
    planner.set_seeds([1, 2, 3])
    z = torch.zeros(model.latent_dim)
    with pytest.raises(ValueError, match="3 per-environment generators .* batch of 2"):
        planner(torch.stack([latent.initial_state(z, z)] * 2))


def test_bad_protocols_are_named(ds, tmp_path):
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("tworoom")).eval(), [0, 0], [1, 1])
    with pytest.raises(ValueError, match="trained on scene 'tworoom', the dataset is 'reacher'"):
        evaluate(ds.folder, EvalConfig(seeds=tuple(range(1)), episodes=1), ckpt=card, progress=False)
    with pytest.raises(ValueError, match="whole number of 5-step blocks"):
        evaluate(ds.folder, EvalConfig(budget=48, policy="random"), progress=False)
    with pytest.raises(ValueError, match="longer than the budget"):
        evaluate(ds.folder, EvalConfig(budget=20, policy="random"), progress=False)
    with pytest.raises(ValueError, match="needs --ckpt"):
        evaluate(ds.folder, EvalConfig(), progress=False)


def test_a_killed_evaluation_resumes_from_its_journal(ds, tmp_path, monkeypatch):
    import torchrl_pcjepa.evaluate as ev

    cfg = EvalConfig(seeds=tuple(range(2)), episodes=3, policy="random")
    full = evaluate(ds.folder, cfg, out=tmp_path / "a", progress=False)
    header, *episodes = (tmp_path / "a" / "episodes.jsonl").read_text().splitlines(keepends=True)
    assert len(episodes) == 6
    kept = [json.loads(e) for e in episodes[:2]]
    for e in kept:  # flipped, so that the summary shows it read them instead of rerunning them
        e["success"] = not e["success"]
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "episodes.jsonl").write_text(
        header + "".join(json.dumps(e) + "\n" for e in kept) + episodes[2][:9])  # killed mid-line
    ran = []
    real = ev.run_episode
    monkeypatch.setattr(ev, "run_episode", lambda *a: ran.append(a[5]) or real(*a))  # a[5]: the seed
    resumed = evaluate(ds.folder, cfg, out=tmp_path / "b", progress=False)
    assert ran == [2, 1000, 1001, 1002]  # only the episodes the journal lacks
    outcomes = {e["episode"]: e["success"] for e in map(json.loads, episodes)}
    outcomes.update({e["episode"]: e["success"] for e in kept})
    expect = [100 * np.mean([outcomes[1000 * s + i] for i in range(3)]) for s in range(2)]
    assert resumed["per_seed"] == pytest.approx(expect)
    assert full["episodes"] == resumed["episodes"] == 6
    lines = (tmp_path / "b" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 7 and all(json.loads(x) for x in lines)  # the partial line is gone
    with pytest.raises(ValueError, match="another run .*config"):
        evaluate(ds.folder, EvalConfig(seeds=tuple(range(3)), episodes=3, policy="random"), out=tmp_path / "b",
                 progress=False)


def test_a_journal_written_before_a_setting_existed_still_resumes(ds, tmp_path):
    cfg = EvalConfig(seeds=(0,), episodes=2, policy="random")
    first = evaluate(ds.folder, cfg, out=tmp_path / "a", progress=False)
    path = tmp_path / "a" / "episodes.jsonl"
    header, *rest = path.read_text().splitlines(keepends=True)
    old = json.loads(header)
    for key in ("goal", "goal_ckpt"):  # as written before goals from targets
        del old["config"][key]
    path.write_text(json.dumps(old) + "\n" + "".join(rest))
    assert evaluate(ds.folder, cfg, out=tmp_path / "a", progress=False)["per_seed"] == first["per_seed"]


def test_a_journal_from_before_datasets_recorded_their_policy_resumes_on_the_same_data(ds, tmp_path):
    import hashlib
    import shutil

    cfg = EvalConfig(seeds=(0,), episodes=2, policy="random")
    first = evaluate(ds.folder, cfg, out=tmp_path / "a", progress=False)
    # The same data as collected before meta.json recorded the data policy: the journal names it
    # by the hash of that meta.json.
    meta = json.loads((ds.folder / "meta.json").read_text())
    assert meta["extra"].pop("policy") == {}
    path = tmp_path / "a" / "episodes.jsonl"
    header, *rest = path.read_text().splitlines(keepends=True)
    old = json.loads(header)
    old["identity"]["dataset_meta_sha256"] = hashlib.sha256(json.dumps(meta).encode()).hexdigest()
    path.write_text(json.dumps(old) + "\n" + "".join(rest))
    assert evaluate(ds.folder, cfg, out=tmp_path / "a", progress=False)["per_seed"] == first["per_seed"]
    # Data collected with another policy is not that dataset, whatever its journal says.
    noisy = shutil.copytree(ds.folder, tmp_path / "noisy")
    meta["extra"]["policy"] = {"noise": 0.5}
    (noisy / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another run .*dataset"):
        evaluate(noisy, cfg, out=tmp_path / "a", progress=False)


@pytest.mark.heavy
def test_a_journal_from_before_cards_were_sealed_resumes_with_the_sealed_card(ds, tmp_path):
    import hashlib

    import torch

    torch.manual_seed(0)
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(),
                            ds.meta.action_mean, ds.meta.action_std)
    cfg = EvalConfig(seeds=(0,), episodes=1)
    first = evaluate(ds.folder, cfg, ckpt=card, out=tmp_path / "e", progress=False)
    path = tmp_path / "e" / "episodes.jsonl"
    header, *rest = path.read_text().splitlines(keepends=True)
    old = json.loads(header)
    unsealed = json.loads(card.read_text())
    unsealed.pop("card_sha256")  # the card as written before cards carried their seal
    old["identity"]["card_sha256"] = hashlib.sha256(json.dumps(unsealed, indent=1).encode()).hexdigest()
    path.write_text(json.dumps(old) + "\n" + "".join(rest))
    assert evaluate(ds.folder, cfg, ckpt=card, out=tmp_path / "e", progress=False)["per_seed"] == first["per_seed"]
    unsealed["stats"] = {"edited": True}  # a card with other content is another run
    old["identity"]["card_sha256"] = hashlib.sha256(json.dumps(unsealed, indent=1).encode()).hexdigest()
    path.write_text(json.dumps(old) + "\n" + "".join(rest))
    with pytest.raises(ValueError, match="another run .*model card"):
        evaluate(ds.folder, cfg, ckpt=card, out=tmp_path / "e", progress=False)


def test_seeds_default_to_the_papers_and_parse_counts_and_lists():
    from torchrl_pcjepa.evaluate import PAPER_SEEDS, parse_seeds

    assert EvalConfig().seeds == PAPER_SEEDS == (1, 25, 35, 36, 40, 42, 65, 80, 83, 99)
    assert parse_seeds("3") == (1, 25, 35) and parse_seeds("0,7") == (0, 7)
    with pytest.raises(ValueError, match="first N of the paper's 10 seeds"):
        parse_seeds("11")
    with pytest.raises(ValueError, match="distinct"):
        parse_seeds("1,1")


@pytest.mark.heavy
def test_a_replaced_checkpoint_or_dataset_is_not_mixed_into_a_journal(ds, tmp_path):
    import shutil

    import torch

    cfg = EvalConfig(seeds=(0,), episodes=1)
    torch.manual_seed(0)
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(),
                            ds.meta.action_mean, ds.meta.action_std)
    evaluate(ds.folder, cfg, ckpt=card, out=tmp_path / "e", progress=False)
    torch.manual_seed(1)  # retrained: other weights under the same path, as `pcjepa train --resume` leaves them
    save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(), ds.meta.action_mean,
                     ds.meta.action_std)
    with pytest.raises(ValueError, match="another run .*model weights"):
        evaluate(ds.folder, cfg, ckpt=card, out=tmp_path / "e", progress=False)
    # A moved dataset is the same run; a re-collected one under the old path is not.
    random = EvalConfig(seeds=(0, 1), episodes=3, policy="random")
    first = evaluate(ds.folder, random, out=tmp_path / "r", progress=False)
    moved = shutil.copytree(ds.folder, tmp_path / "moved")
    assert evaluate(moved, random, out=tmp_path / "r", progress=False)["per_seed"] == first["per_seed"]
    other = collect("reacher", 3, tmp_path / "other", seed=5, max_steps=60, progress=False)
    shutil.rmtree(moved)
    shutil.copytree(other.folder, moved)
    with pytest.raises(ValueError, match="another run .*dataset.*start-goal tasks"):
        evaluate(moved, random, out=tmp_path / "r", progress=False)
    assert first["identity"]["tasks_sha256"] != evaluate(moved, random, progress=False)["identity"]["tasks_sha256"]


def test_degraded_scans_reproduce_per_episode_and_reach_the_goal_only_in_scope_both(ds):
    import torch

    from torchrl_pcjepa import make_env
    from torchrl_pcjepa.evaluate import _reseed_perturbations, perturbed

    states = ds.frames["state"].numpy()
    td = {"state": torch.from_numpy(states[0]), "goal_state": torch.from_numpy(states[30])}

    def reset(cfg, seed):
        env = perturbed(make_env("reacher"), cfg)
        _reseed_perturbations(env, seed)
        from tensordict import TensorDict

        return env.reset(TensorDict(td, []), set_state=True)

    clean = reset(EvalConfig(), 0)
    obs = reset(EvalConfig(noise=0.005, dropout=0.25), 3)
    again = reset(EvalConfig(noise=0.005, dropout=0.25), 3)
    both = reset(EvalConfig(noise=0.005, dropout=0.25, scope="both"), 3)
    assert torch.equal(obs["point_cloud"], again["point_cloud"])
    assert not torch.equal(obs["point_cloud"], reset(EvalConfig(noise=0.005, dropout=0.25), 4)["point_cloud"])
    hits = lambda c: int((~(c == -1).all(-1)).sum())  # noqa: E731
    assert hits(obs["point_cloud"]) == round(0.75 * hits(clean["point_cloud"]))
    assert torch.equal(obs["goal_point_cloud"], clean["goal_point_cloud"])
    assert hits(both["goal_point_cloud"]) == round(0.75 * hits(clean["goal_point_cloud"]))


def test_degradation_settings_are_checked():
    with pytest.raises(ValueError, match="scope must be one of"):
        EvalConfig(scope="goal")
    with pytest.raises(ValueError, match="dropout is the share"):
        EvalConfig(dropout=1.0)
    with pytest.raises(ValueError, match="random policy does not look"):
        EvalConfig(policy="random", noise=0.005)
