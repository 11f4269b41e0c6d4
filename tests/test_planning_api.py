"""The planning parts as a TorchRL user composes them: specs, batched envs, runners, devices."""

import re
from functools import partial
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from conftest import condition, tiny_config
from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import PointJEPA
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, LatentMPC, make_planner, mpc_env
from torchrl_pcjepa.planning.window import newest, record_action

TINY = CEMConfig(samples=16, iterations=2, top_k=4, precision="fp32")
MEAN, STD = torch.tensor([0.1, -0.2]), torch.tensor([0.5, 0.8])
CAPS = (10, 15)  # env steps: episodes of 2 and 3 blocks of 5


@pytest.fixture(autouse=True)
def _threads():
    """Batched envs reset torch's thread count when they close; keep the suite's setting."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def jepa():
    torch.manual_seed(0)
    return condition(PointJEPA(tiny_config("tworoom")).eval())


@pytest.fixture
def policy(jepa):
    return LatentMPC(make_planner("ours", LatentEnv(jepa, MEAN, STD), TINY, seed=0))


def _windows(latent_env, lengths, seed=0):
    """A batch of states whose windows hold ``lengths`` latents."""
    g = torch.Generator().manual_seed(seed)
    b, d = len(lengths), latent_env.jepa.cfg.encoder.latent
    td = latent_env.initial_state(torch.randn(b, d, generator=g), torch.randn(b, d, generator=g))
    td["latent_history"] = torch.randn(td["latent_history"].shape, generator=g)
    td["action_history"] = torch.randn(td["action_history"].shape, generator=g)
    td["history_len"] = torch.tensor(lengths)[:, None]
    return td


def _capped(caps=CAPS):
    return [partial(make_env, "tworoom", max_episode_steps=cap, seed=i) for i, cap in enumerate(caps)]


def test_the_latent_env_passes_check_env_specs_and_starts_from_a_default_state(jepa):
    env = LatentEnv(jepa, MEAN, STD)
    check_env_specs(env)
    td = env.reset()
    assert td["history_len"].item() == 1 and not td["latent_history"].any() and not td["goal_latent"].any()
    given = env.initial_state(torch.ones(32), torch.full((32,), 2.0))
    assert torch.equal(env.reset(given.clone())["goal_latent"], given["goal_latent"])


def test_each_window_of_a_batch_keeps_its_own_history_length(jepa):
    env = LatentEnv(jepa, MEAN, STD)
    td = _windows(env, [1, 2, 3])
    action = torch.randn(3, 10, generator=torch.Generator().manual_seed(1))
    batch = env.step(td.clone().set("action", action))["next"]
    assert batch["history_len"].squeeze(-1).tolist() == [2, 3, 3]
    for i in range(3):
        alone = env.step(td[i].clone().set("action", action[i]))["next"]
        torch.testing.assert_close(batch[i].select(*alone.keys()).to_dict(), alone.to_dict(), atol=1e-6, rtol=1e-6)
    # the model's predictor module, which the step runs, reads each window to its own length
    acts = record_action(td["action_history"], td["history_len"], action)
    predicted = jepa.predictor_module()(td.clone().set("action_history", acts))["next_latent"]
    torch.testing.assert_close(predicted, newest(batch["latent_history"], batch["history_len"]))
    alone = jepa.predict_last(td["latent_history"][:1, :1], acts[:1, :1])
    torch.testing.assert_close(predicted[:1], alone)
    # our planner scores every window with its own length
    planner = make_planner("ours", env, TINY)
    plans = torch.randn(3, 4, 5, 10, generator=torch.Generator().manual_seed(2))
    costs = planner.terminal_cost(td, plans)
    for i in range(3):
        torch.testing.assert_close(costs[i:i + 1], planner.terminal_cost(td[i:i + 1], plans[i:i + 1]))


def _assert_episodes_restart_the_policy(data, receding=5):
    """Where an episode starts, the window holds one latent, no plan is left (the primer's reset) and
    the policy replans, as it does where its plan is used up; elsewhere it executes the next block.
    Each step grows the window by one latent."""
    init = data["is_init"].squeeze(-1)
    n, left = data["history_len"].squeeze(-1), data["plan_left"].squeeze(-1)
    assert init.any() and (n[init] == 1).all() and (left[init] == 0).all() and (n[~init] > 1).all()
    due = init | (left == 0)
    # An episode that ends inside a block makes MultiAction skip the block's last env step, and with
    # it the transforms: that last "next" is the env's final observation, not a window to plan from.
    live = ~data["next", "done"].squeeze(-1)
    nxt, nxt_left = data["next", "history_len"].squeeze(-1), data["next", "plan_left"].squeeze(-1)
    assert (nxt[live] == (n[live] + 1).clamp(max=3)).all()
    assert (nxt_left[live & due] == receding - 1).all()
    assert (nxt_left[live & ~due] == left[live & ~due] - 1).all()


@pytest.mark.parametrize("layout", ["mpc env over a batch", "batch of mpc envs"])
def test_a_collector_runs_mpc_envs_with_different_episode_caps_to_its_frame_budget(policy, layout):
    if layout == "mpc env over a batch":
        env = mpc_env(SerialEnv(2, _capped()), policy)
    else:
        env = SerialEnv(2, [lambda make=make: mpc_env(make(), policy) for make in _capped()])
    collector = Collector(env, policy, frames_per_batch=12, total_frames=24)
    batches = list(collector)
    collector.shutdown()
    assert sum(b.numel() for b in batches) == 24
    data = torch.cat(batches, 1)  # (env, time)
    for i, cap in enumerate(CAPS):
        init, truncated = data["is_init"][i].squeeze(-1), data["next", "truncated"][i].squeeze(-1)
        starts = init.nonzero().squeeze(-1).tolist()
        assert starts[0] == 0 and truncated.any()
        for a, b in zip(starts, starts[1:]):  # every whole episode: at most its cap, exactly it if truncated
            assert b - a <= cap // 5 and (not truncated[b - 1] or b - a == cap // 5)
    assert (data["history_len"][0] != data["history_len"][1]).any()  # the two envs' windows differ in length
    _assert_episodes_restart_the_policy(data)


@pytest.mark.slow
def test_a_collector_runs_over_a_parallel_env(policy):
    env = mpc_env(ParallelEnv(2, _capped()), policy)
    collector = Collector(env, policy, frames_per_batch=8, total_frames=16)
    data = torch.cat(list(collector), 1)
    collector.shutdown()
    assert data.numel() == 16
    _assert_episodes_restart_the_policy(data)


def test_rollout_stops_at_a_done_or_resets_the_environments_that_end(policy):
    single = mpc_env(make_env("tworoom", max_episode_steps=10, seed=3), policy)
    td = single.rollout(6, policy, break_when_any_done=True)
    assert td.shape[0] <= 2 and td["next", "done"][-1].all()
    batch = mpc_env(SerialEnv(2, _capped()), policy)
    td = batch.rollout(7, policy, break_when_any_done=False)
    assert td.shape == (2, 7) and td["next", "done"][0].any()
    _assert_episodes_restart_the_policy(td)


def test_a_rollout_and_a_collector_drive_the_policy_to_the_same_actions(policy):
    """``play_episode`` (evaluation) runs ``env.rollout``; a Collector gives the same actions for the same seeds."""
    env = mpc_env(make_env("tworoom", seed=5), policy)
    env.set_seed(5)
    policy.set_seed(1)
    by_rollout = env.rollout(6, policy, break_when_any_done=False)
    env.set_seed(5)
    collector = Collector(env, policy, frames_per_batch=6, total_frames=6)
    policy.set_seed(1)
    by_collector = next(iter(collector))
    collector.shutdown()
    assert torch.equal(by_rollout["action"], by_collector["action"])
    assert torch.equal(by_rollout["next", "history_len"], by_collector["next", "history_len"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_planning_runs_on_the_model_device():
    torch.manual_seed(0)
    jepa = condition(PointJEPA(tiny_config("tworoom")).eval()).cuda()
    latent = LatentEnv(jepa, MEAN, STD)
    assert latent.device.type == "cuda"
    check_env_specs(latent)
    planner = make_planner("ours", latent, TINY)
    td = _windows(latent, [1, 3]).to("cuda")
    assert planner(td)["plan"].device.type == "cuda"
    policy = LatentMPC(planner)
    env = mpc_env(make_env("tworoom", seed=0), policy)
    td = env.rollout(6, policy, break_when_any_done=False)
    assert td["action"].device.type == "cpu" and td["next", "goal_latent"].device.type == "cpu"
    assert len(policy.solve_times) >= 2


def _python_blocks(markdown: Path) -> list[str]:
    """The fenced ``python`` blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```", markdown.read_text(), flags=re.S | re.M)


ROOT = Path(__file__).resolve().parents[1]
DOC_PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_the_docs_hold_python_blocks_to_run():
    assert len(_python_blocks(ROOT / "README.md")) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("page", DOC_PAGES, ids=lambda p: p.name)
def test_the_python_blocks_of_the_docs_run_as_written(page, monkeypatch):
    monkeypatch.chdir(ROOT)
    for i, block in enumerate(_python_blocks(page)):
        exec(compile(block, f"{page.name} block {i + 1}", "exec"), {})
