import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_pcjepa import ENV_NAMES, make_env

LIGHT = ["tworoom", "pusht", "reacher"]


def _env(name, cube_env, **kw):
    return cube_env if name == "cube" and not kw else make_env(name, **kw)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_specs_hold(name, cube_env):
    env = _env(name, cube_env)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["point_cloud"].shape == (10000, 3) and td["point_cloud"].dtype == torch.float32
    assert td["state"].shape == (env.scene.state_dim,) and td["state"].dtype == torch.float64
    assert td["target"].shape == (env.scene.target_dim,)
    assert td["goal_point_cloud"].shape == (10000, 3)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_success_margin_is_under_one_exactly_where_the_success_rule_holds(name, cube_env, rng):
    """A search descends the margin to meet the rule, so the two must agree on every state between
    a goal and a start (Cube's rule includes its bound)."""
    scene = _env(name, cube_env).scene
    start, goal = scene.sample_task(rng)
    outcomes = set()
    for lam in np.linspace(0, 1, 201):
        state = goal + lam * (start - goal)
        margin, ok = scene.success_margin(state, goal), scene.success(state, goal)
        assert ok == (margin <= 1 if name == "cube" else margin < 1), (lam, margin)
        outcomes.add(ok)
    assert outcomes == {True, False} and scene.success_margin(goal, goal) == 0


@pytest.mark.parametrize("name", ENV_NAMES)
def test_reset_to_a_recorded_state_round_trips(name, cube_env, rng):
    env = _env(name, cube_env)
    start, goal = env.scene.sample_task(rng)
    td = TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, [])
    out = env.reset(td, set_state=True)
    assert torch.equal(out["state"], torch.from_numpy(start))
    assert torch.equal(out["goal_state"], torch.from_numpy(goal))
    assert torch.equal(out["goal_point_cloud"], env.cloud_of(goal))
    np.testing.assert_array_equal(out["goal_target"].numpy(), env.target_of(goal))


@pytest.mark.heavy
@pytest.mark.parametrize("name", LIGHT)
def test_rollouts_batch_in_parallel_processes(name):
    penv = ParallelEnv(2, functools.partial(make_env, name), mp_start_method="spawn")
    try:
        penv.set_seed(3)
        roll = penv.rollout(5, break_when_any_done=False)
        assert roll["next", "point_cloud"].shape == (2, 5, 10000, 3)
        assert not torch.equal(roll["next", "state"][0, -1], roll["next", "state"][1, -1])
    finally:
        penv.close()


@pytest.mark.slow
def test_cube_rolls_out_in_parallel_processes():
    penv = ParallelEnv(2, functools.partial(make_env, "cube"), mp_start_method="spawn")
    try:
        roll = penv.rollout(3, break_when_any_done=False)
        assert roll["next", "point_cloud"].shape == (2, 3, 10000, 3)
    finally:
        penv.close()


def test_serial_env_and_seeding_are_deterministic():
    def roll(seed):
        env = SerialEnv(2, functools.partial(make_env, "tworoom"))
        env.set_seed(seed)
        torch.manual_seed(seed)
        return env.rollout(8, break_when_any_done=False)

    a, b, c = roll(1), roll(1), roll(2)
    assert torch.equal(a["next", "point_cloud"], b["next", "point_cloud"])
    assert torch.equal(a["next", "state"], b["next", "state"])
    assert not torch.equal(a["state"], c["state"])


def test_cube_is_deterministic_under_set_seed(cube_env):
    cube_env.set_seed(5)
    a = cube_env.reset()["state"]
    cube_env.set_seed(5)
    b = cube_env.reset()["state"]
    assert torch.equal(a, b)


def test_success_terminates_and_the_cap_truncates():
    env = make_env("tworoom", max_episode_steps=3)
    td = TensorDict({"state": torch.tensor([50.0, 100.0], dtype=torch.float64),
                     "goal_state": torch.tensor([70.0, 100.0], dtype=torch.float64)}, [])
    td = env.reset(td, set_state=True)
    td["action"] = torch.tensor([1.0, 0.0])
    out = env.step(td)["next"]  # 55 px: still 15 px away from the goal, inside the 16 px radius
    assert out["terminated"].item() and out["done"].item() and out["reward"].item() == 1.0
    td = env.reset(TensorDict({"state": torch.tensor([50.0, 100.0], dtype=torch.float64),
                               "goal_state": torch.tensor([150.0, 100.0], dtype=torch.float64)}, []),
                   set_state=True)
    flags = []
    for _ in range(3):
        td = env.step(td.set("action", torch.zeros(2)))["next"]
        flags.append((td["terminated"].item(), td["truncated"].item()))
    assert flags == [(False, False), (False, False), (False, True)]


def test_target_is_in_the_sensor_frame():
    env = make_env("tworoom")
    td = env.reset()
    agent = env.scene.target_world(td["state"].numpy())[0][0]
    np.testing.assert_allclose(td["target"].numpy(), env.sensor.world_to_sensor(agent), rtol=1e-6)


def test_custom_resolution():
    env = make_env("pusht", width=40, height=30)
    assert env.reset()["point_cloud"].shape == (1200, 3)


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="valid names: cube, pusht, reacher, tworoom"):
        make_env("pong")
    with pytest.raises(ValueError, match="width"):
        make_env("tworoom", width=0)
    env = make_env("tworoom")
    td = env.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        env.step(td.set("action", torch.zeros(3)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.set("action", torch.tensor([float("nan"), 0.0])))
    bad = TensorDict({"state": torch.zeros(3, dtype=torch.float64),
                      "goal_state": torch.zeros(2, dtype=torch.float64)}, [])
    with pytest.raises(ValueError, match=r"state must have shape \(2,\)"):
        env.reset(bad, set_state=True)
    with pytest.raises(KeyError, match="goal_state"):
        env.reset(TensorDict({"state": torch.zeros(2, dtype=torch.float64)}, []), set_state=True)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_actions_beyond_the_spec_act_as_clipped(name, cube_env, rng):
    # One rule for every scene: the spec's bounds hold, whatever the benchmark did beyond them.
    env = _env(name, cube_env)
    start, goal = env.scene.sample_task(rng)
    inside = torch.from_numpy(rng.uniform(-1.0, 1.0, env.action_spec.shape).astype(np.float32))
    inside[:2] = torch.tensor([1.0, -1.0])
    beyond = inside.clone()
    beyond[:2] = torch.tensor([1000.0, -7.0])

    task = TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, [])

    def after(action):
        td = env.reset(task.clone(), set_state=True)
        return env.step(td.set("action", action))["next", "state"]

    assert torch.equal(after(beyond), after(inside))


def test_reset_refuses_a_start_that_cannot_exist(cube_env):
    env = make_env("tworoom")
    inside_wall = TensorDict({"state": torch.tensor([112.0, 150.0], dtype=torch.float64),
                              "goal_state": torch.tensor([60.0, 100.0], dtype=torch.float64)}, [])
    with pytest.raises(ValueError, match="inside the central wall"):
        env.reset(inside_wall, set_state=True)
    start, goal = cube_env.scene.sample_task(np.random.default_rng(0))
    fast = start.copy()
    fast[21:] = 1e11
    task = TensorDict({"state": torch.from_numpy(fast), "goal_state": torch.from_numpy(goal)}, [])
    with pytest.raises(ValueError, match="beyond MuJoCo's limit"):
        cube_env.reset(task, set_state=True)


def test_a_diverging_step_raises_instead_of_resetting():
    env = make_env("reacher")
    task = TensorDict({"state": torch.tensor([0.0, 0.0, 1e6, 0.0], dtype=torch.float64),
                       "goal_state": torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)}, [])
    td = env.reset(task, set_state=True)
    with pytest.raises(ValueError, match="diverged during the step"):
        env.step(td.set("action", torch.zeros(2)))
