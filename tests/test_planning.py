import json
import resource
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import condition, tiny_config
from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import PointJEPA, WorldModelConfig
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, LatentMPC, block_bounds, make_planner, mpc_env

SMALL = CEMConfig(samples=32, iterations=3, top_k=6, precision="fp32")
MEAN, STD = torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8])


@pytest.fixture(scope="module")
def latent_env():
    torch.manual_seed(0)
    jepa = condition(PointJEPA(tiny_config("tworoom")).eval())
    return LatentEnv(jepa, MEAN, STD)


def _state(env, n=1):
    g = torch.Generator().manual_seed(n)
    td = env.initial_state(torch.randn(32, generator=g), torch.randn(32, generator=g))
    return td


def _episode_start(policy, td):
    """A policy input at an episode's first step, as mpc_env's InitTracker and primer make it."""
    return policy.make_tensordict_primer()(td.set("is_init", torch.ones(*td.batch_size, 1, dtype=torch.bool)))


@pytest.mark.parametrize("kind", ["ours", "torchrl-cem", "mppi"])
def test_every_planner_plans_in_bounds_without_nan(latent_env, kind):
    torch.manual_seed(0)  # TorchRL's planners draw from the global generator
    planner = make_planner(kind, latent_env, CEMConfig(samples=32, iterations=3, top_k=6, precision="fp32",
                                                      clip=True))
    out = planner(_state(latent_env).clone())
    a = out["action"]
    lo, hi = block_bounds(MEAN, STD, frameskip=5)
    assert a.shape == (10,) and torch.isfinite(a).all()
    assert (a >= lo - 1e-6).all() and (a <= hi + 1e-6).all()


def test_our_cem_leaves_candidates_unclipped_by_default(latent_env):
    """The paper's CEM never clips; the raw actions sent to the env are clamped by LatentMPC."""
    lo, hi = block_bounds(MEAN, STD, frameskip=5)
    cfg = CEMConfig(samples=32, iterations=1, top_k=6, precision="fp32", init_std=10.0)
    plan = make_planner("ours", latent_env, cfg, seed=0)(_state(latent_env).clone())["plan"]
    assert ((plan < lo) | (plan > hi)).any()
    policy = LatentMPC(make_planner("ours", latent_env, cfg))
    raw = policy(_episode_start(policy, _state(latent_env)))["action"]
    assert raw.shape == (5, 2) and raw.abs().max() <= 1.0


def test_stock_planners_run_on_the_latent_env_at_a_batch(latent_env):
    td = torch.stack([_state(latent_env, i) for i in range(3)])
    for kind in ("ours", "torchrl-cem"):
        assert make_planner(kind, latent_env, SMALL)(td.clone())["action"].shape == (3, 10)
    assert make_planner("ours", latent_env, SMALL)(td.clone())["plan"].shape == (3, 5, 10)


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
        torch.manual_seed(1)
        planner = make_planner(kind, latent_env, cfg, seed=1 if kind == "ours" else None)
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
    with pytest.raises(ValueError, match="torch.manual_seed"):
        make_planner("torchrl-cem", latent_env, seed=1)
    with pytest.raises(ValueError, match="action statistics"):
        LatentEnv(latent_env.jepa, torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match=r"history_len must be in \[1, 3\]"):
        latent_env.rand_step(latent_env.reset(td.set("goal_latent", torch.zeros(32))
                                              .set("history_len", torch.full((1,), 4))))
    with pytest.raises(KeyError, match="mpc_env"):
        LatentMPC(make_planner("ours", latent_env, SMALL))(_state(latent_env))


def test_mpc_loop_runs_on_the_real_env_and_memory_stays_flat(latent_env):
    env = make_env("tworoom", seed=0)
    policy = LatentMPC(make_planner("ours", latent_env, SMALL))
    menv = mpc_env(env, policy)
    rss, solves = [], 0
    for episode in range(12):
        td = menv.rollout(10, policy)  # ends early where an episode does (a start may already be solved)
        assert td["next", "latent_history"].shape[1:] == (3, 32) and (td["next", "history_len"] <= 3).all()
        solves += -(-td.shape[0] // 5)  # receding horizon 5 blocks: a solve every 5 steps
        rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    assert len(policy.solve_times) == solves
    assert rss[-1] - rss[2] < 50_000  # kB: no growth with replans
    assert np.isfinite(env.scene.get_state()).all()


def test_an_episode_plans_the_same_whatever_ran_before_it(latent_env):
    policy = LatentMPC(make_planner("ours", latent_env, SMALL))
    policy.set_seed(7)
    first = policy(_episode_start(policy, _state(latent_env)))["action_block"]
    policy.set_seed(3)
    policy(_episode_start(policy, _state(latent_env, 2)))  # another episode in between, as in an evaluation worker
    policy.set_seed(7)
    assert torch.equal(policy(_episode_start(policy, _state(latent_env)))["action_block"], first)


REFERENCE = Path(__file__).parent / "data" / "planner_reference.pt"


def test_plans_and_latent_steps_equal_those_recorded_before_the_planning_refactor():
    """Recorded at commit 5504d0e (before the KV-cache rollout moved into ``Predictor`` and the
    window became per-environment state) on a two-block tiny predictor with random conditioning:
    LatentEnv steps, our CEM's plans in fp32 and bf16 (32 × 3, top 6, seeds 0 and 1, histories of
    1–3 latents, batch 2 and unbatched) and TorchRL's CEMPlanner after ``torch.manual_seed(0)``."""
    ref = torch.load(REFERENCE, weights_only=True)
    jepa = PointJEPA(WorldModelConfig.from_dict(json.loads(ref["config"])))
    missing, unexpected = jepa.load_state_dict({k.removeprefix("weights."): v for k, v in ref.items()
                                                if k.startswith("weights.")}, strict=False)
    assert not unexpected and {k.split(".")[0] for k in missing} == {"encoder", "projector"}  # unused from latents
    env = LatentEnv(jepa.eval(), ref["action_mean"], ref["action_std"])
    for n in (1, 2, 3):
        td = env.initial_state(ref["latents"][:, 0], ref["goal"])
        td["latent_history"][:, :n] = ref["latents"][:, :n]
        td["action_history"][:, :n - 1] = ref["actions"][:, :n - 1]
        td["history_len"][:] = n
        step = env.step(env.reset(td.clone()).set("action", ref["step_action"]))["next"]
        for key in ("latent_history", "action_history", "reward"):
            torch.testing.assert_close(step[key], ref[f"step.h{n}.{key}"], atol=1e-5, rtol=1e-5)
        for precision in ("fp32", "bf16"):
            cfg = CEMConfig(samples=32, iterations=3, top_k=6, precision=precision)
            plan = make_planner("ours", env, cfg, seed=0)(td.clone())["plan"]
            torch.testing.assert_close(plan, ref[f"cem.{precision}.h{n}.plan"], atol=1e-5, rtol=1e-5)
            single = make_planner("ours", env, cfg, seed=1)(td[0].clone())["plan"]
            torch.testing.assert_close(single, ref[f"cem.{precision}.h{n}.single_plan"], atol=1e-5, rtol=1e-5)
        stock = make_planner("torchrl-cem", env, CEMConfig(samples=32, iterations=3, top_k=6))
        torch.manual_seed(0)
        torch.testing.assert_close(stock(td.clone())["action"], ref[f"torchrl-cem.h{n}.action"], atol=1e-5,
                                   rtol=1e-5)


def test_auto_precision_plans_in_bf16_only_where_bf16_is_fast(latent_env, monkeypatch):
    import torchrl_pcjepa.planning.cem as cem

    assert CEMConfig().precision == "auto" and not cem.fast_bf16("meta")
    for fast, expect in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(cem, "fast_bf16", lambda device, fast=fast: fast)
        planner = make_planner("ours", latent_env, CEMConfig(samples=32, iterations=1, top_k=6))
        assert planner.precision == expect
        dtype = next(planner._rollout_model.parameters()).dtype
        assert dtype == (torch.bfloat16 if fast else torch.float32)
    with pytest.raises(ValueError, match="'bf16', 'fp32' or 'auto'"):
        make_planner("ours", latent_env, CEMConfig(precision="fp16"))
