import resource

import numpy as np
import pytest
import torch

from conftest import condition, tiny_config
from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import PointJEPA
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, LatentMPC, make_planner, mpc_env
from torchrl_pcjepa.planning.latent_env import block_bounds

SMALL = CEMConfig(samples=32, iterations=3, top_k=6, precision="fp32")


@pytest.fixture(scope="module")
def latent_env():
    torch.manual_seed(0)
    jepa = condition(PointJEPA(tiny_config("tworoom")).eval())
    return LatentEnv(jepa, torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8]))


def _state(env, n=1):
    g = torch.Generator().manual_seed(n)
    td = env.initial_state(torch.randn(32, generator=g), torch.randn(32, generator=g))
    return td


@pytest.mark.parametrize("kind", ["ours", "torchrl-cem", "mppi"])
def test_every_planner_plans_in_bounds_without_nan(latent_env, kind):
    planner = make_planner(kind, latent_env, CEMConfig(samples=32, iterations=3, top_k=6, precision="fp32",
                                                      clip=True), seed=0)
    out = planner(_state(latent_env).clone())
    a = out["action"]
    lo, hi = block_bounds(torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8]))
    assert a.shape == (10,) and torch.isfinite(a).all()
    assert (a >= lo - 1e-6).all() and (a <= hi + 1e-6).all()


def test_our_cem_leaves_candidates_unclipped_by_default(latent_env):
    """The paper's CEM never clips; the raw actions sent to the env are clamped by LatentMPC."""
    lo, hi = block_bounds(torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8]))
    cfg = CEMConfig(samples=32, iterations=1, top_k=6, precision="fp32", init_std=10.0)
    plan = make_planner("ours", latent_env, cfg, seed=0)(_state(latent_env).clone())["plan"]
    assert ((plan < lo) | (plan > hi)).any()
    raw = LatentMPC(make_planner("ours", latent_env, cfg), torch.tensor([0.1, -0.2]),
                    torch.tensor([0.5, 0.8]))(_state(latent_env).clone())["action"]
    assert raw.abs().max() <= 1.0


def test_stock_planners_run_on_the_latent_env_at_a_batch(latent_env):
    td = torch.stack([_state(latent_env, i) for i in range(3)])
    for kind in ("ours", "torchrl-cem"):
        assert make_planner(kind, latent_env, SMALL)(td.clone())["action"].shape == (3, 10)


def test_reward_sum_ranks_like_the_terminal_cost(latent_env):
    td = _state(latent_env)
    plans = torch.randn(1, 16, 5, 10)
    ours = make_planner("ours", latent_env, SMALL)
    cost = ours.terminal_cost(td.unsqueeze(0), plans)[0]
    returns = []
    for p in plans[0]:
        t = latent_env.reset(td.clone())
        total = 0.0
        for blk in p:
            t = latent_env.step(t.set("action", blk))
            total += t["next", "reward"].item()
            t = t["next"]
        returns.append(total)
    assert cost.std() > 1e-3 * cost.mean()  # the plans differ, so the ranking says something
    assert torch.equal(torch.tensor(returns).argsort(descending=True), cost.argsort())


def test_our_cem_is_no_worse_than_torchrl_cem_on_the_same_objective(latent_env):
    cfg = CEMConfig(samples=64, iterations=5, top_k=8, precision="fp32")
    td = _state(latent_env)
    ours = make_planner("ours", latent_env, cfg, seed=1)
    costs = {}
    for kind in ("ours", "torchrl-cem"):
        planner = make_planner(kind, latent_env, cfg, seed=1)
        if kind == "ours":
            plan = planner(td.clone())["plan"]
        else:  # TorchRL returns the first block of its final mean; compare whole-plan costs via ours
            first = planner(td.clone())["action"]
            plan = torch.cat([first[None], torch.zeros(4, 10)])
        costs[kind] = float(ours.terminal_cost(td.unsqueeze(0), plan[None, None])[0, 0])
    assert costs["ours"] <= costs["torchrl-cem"] + 1e-6


def test_same_seed_gives_the_same_plan(latent_env):
    td = _state(latent_env)
    a = make_planner("ours", latent_env, SMALL, seed=3)(td.clone())["plan"]
    b = make_planner("ours", latent_env, SMALL, seed=3)(td.clone())["plan"]
    c = make_planner("ours", latent_env, SMALL, seed=4)(td.clone())["plan"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_non_finite_costs_raise_with_their_iteration(latent_env):
    td = _state(latent_env)
    td["goal_latent"][0] = float("nan")
    with pytest.raises(FloatingPointError, match="iteration 0"):
        make_planner("ours", latent_env, SMALL)(td)


def test_bad_inputs_are_named(latent_env):
    td = _state(latent_env)
    with pytest.raises(ValueError, match="goal_latent has 7 values"):
        latent_env.reset(td.set("goal_latent", torch.zeros(7)))
    with pytest.raises(ValueError, match="top_k"):
        make_planner("ours", latent_env, CEMConfig(samples=4, top_k=1))
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("gradient", latent_env)
    with pytest.raises(ValueError, match="action statistics"):
        LatentEnv(latent_env.jepa, torch.zeros(3), torch.ones(3))


def test_mpc_loop_runs_on_the_real_env_and_memory_stays_flat(latent_env):
    env = make_env("tworoom", seed=0)
    menv = mpc_env(env, latent_env.jepa)
    policy = LatentMPC(make_planner("ours", latent_env, SMALL), torch.tensor([0.1, -0.2]),
                       torch.tensor([0.5, 0.8]))
    rss = []
    for episode in range(12):
        policy.reset()
        td = menv.reset()
        for _ in range(10):
            td = menv.step(policy(td))["next"]
            assert td["latent_history"].shape == (3, 32) and int(td["history_len"]) <= 3
        rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    assert len(policy.solve_times) == 12 * 2  # receding horizon 5 blocks: two solves per 50 steps
    assert rss[-1] - rss[2] < 50_000  # kB: no growth with replans
    assert np.isfinite(env.scene.get_state()).all()


def test_an_episode_plans_the_same_whatever_ran_before_it(latent_env):
    mean, std = torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8])
    policy = LatentMPC(make_planner("ours", latent_env, SMALL), mean, std)
    policy.reset(seed=7)
    first = policy(_state(latent_env).clone())["action_block"]
    policy.reset(seed=3)
    policy(_state(latent_env, 2).clone())  # another episode in between, as in an evaluation worker
    policy.reset(seed=7)
    assert torch.equal(policy(_state(latent_env).clone())["action_block"], first)
