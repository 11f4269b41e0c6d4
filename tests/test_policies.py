"""Data-collection policies (envs/policies.py): interface, determinism, bounds and what each one achieves.

Measured with these seeds (the thresholds below leave a margin under them):
- Two-Room expert (noise 2.0, repeat 0.05): 22/30 episodes reach the goal within 100 steps (1000 episodes:
  73 %); different-room tasks: 17/20 cross the wall through the door within 100 steps (300 episodes: 86 %,
  45 % also reach the goal). Noise-free, the expert reaches every goal.
- Push-T expert (noise 0.1), 20 episodes of 200 steps: median block displacement 156 px, median |rotation|
  1.76 rad, 100 % / 95 % of episodes over 30 px / 0.2 rad, 80 % reach the goal (the benchmark's joint rule).
- Cube plan oracle, one fixed task (``retarget=False``, replanning), 20 episodes of 200 steps: 20/20 put the
  cube on the target (60 episodes: 100 %; without replanning 95 %; the Markov oracle with "noisy" noise 97 %).
- Cube plan oracle as ogbench's play generator (a new target whenever a plan is over), 20 episodes: 3.0
  tasks per episode; 38.7 % of the protocol's 25-step pairs have the cube within 4 cm of where it started
  (one task per episode: 68.6 %).
"""

import doctest

import numpy as np
import pytest

from envs import make_scene, policies
from envs.policies import (POLICIES, CubeOracle, DataPolicy, PushTExpert, ReacherRandom, TwoRoomExpert,
                           make_policy)
from envs.pusht import wrap_angle
from envs.tworoom import DOOR_HALF, DOOR_MARGIN, DOOR_Y, WALL_X

NAMES = ("tworoom", "pusht", "reacher", "cube")


@pytest.fixture(scope="module")
def scenes():
    return {}


def get_scene(scenes, name):
    if name not in scenes:
        scenes[name] = make_scene(name)
    return scenes[name]


def rollout(scene, policy, rng, steps, task=None):
    """One episode: (start, goal, states (steps+1, d), actions (steps, a), reached at any step)."""
    start, goal = task if task is not None else scene.sample_task(rng)
    scene.reset_to(start, goal)
    policy.reset(scene, rng)
    states, actions, reached = [scene.get_state()], [], False
    for _ in range(steps):
        a = policy.act(scene, rng)
        actions.append(a)
        reached |= scene.step(a)
        states.append(scene.get_state())
    return start, goal, np.array(states), np.array(actions), reached


# -- interface ---------------------------------------------------------------------------------------
def test_make_policy_names_and_types():
    assert set(POLICIES) == set(NAMES)
    for name, cls in (("tworoom", TwoRoomExpert), ("pusht", PushTExpert), ("reacher", ReacherRandom),
                      ("cube", CubeOracle)):
        p = make_policy(name)
        assert isinstance(p, cls) and isinstance(p, DataPolicy)
    assert make_policy("tworoom", action_noise=0.5).action_noise == 0.5


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="valid names: cube, pusht, reacher, tworoom"):
        make_policy("maze")
    with pytest.raises(ValueError, match="oracle"):
        make_policy("cube", oracle="astar")


def test_docstring_examples():
    result = doctest.testmod(policies, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 3 and result.failed == 0


@pytest.mark.parametrize("name", NAMES)
def test_action_shape_dtype_bounds(scenes, name):
    scene = get_scene(scenes, name)
    policy = make_policy(name)
    _, _, _, actions, _ = rollout(scene, policy, np.random.default_rng(5), 40)
    assert actions.shape == (40, scene.action_dim) and actions.dtype == np.float64
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= 1.0)
    single = policy.act(scene, np.random.default_rng(0))
    assert single.shape == (scene.action_dim,) and single.dtype == np.float64


@pytest.mark.parametrize("name,kwargs", [(n, {}) for n in NAMES] + [("cube", {"oracle": "markov"})])
def test_deterministic_given_seed(scenes, name, kwargs):
    scene = get_scene(scenes, name)
    runs = []
    for seed in (11, 11, 12):
        policy = make_policy(name, **kwargs)
        _, _, states, actions, _ = rollout(scene, policy, np.random.default_rng(seed), 30)
        runs.append((states, actions))
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][0], runs[1][0])
    assert not np.array_equal(runs[0][1], runs[2][1])


def test_same_policy_object_reused_is_deterministic(scenes):
    scene, policy = get_scene(scenes, "tworoom"), make_policy("tworoom")
    a = rollout(scene, policy, np.random.default_rng(3), 50)[3]
    rollout(scene, policy, np.random.default_rng(99), 17)  # an episode in between leaves nothing behind
    b = rollout(scene, policy, np.random.default_rng(3), 50)[3]
    assert np.array_equal(a, b)


# -- Two-Room ----------------------------------------------------------------------------------------
def test_tworoom_expert_reaches_goal(scenes):
    scene, policy = get_scene(scenes, "tworoom"), make_policy("tworoom")
    rng = np.random.default_rng(0)
    reached = [rollout(scene, policy, rng, 100)[4] for _ in range(30)]
    assert np.mean(reached) >= 0.6  # measured 22/30


def test_tworoom_noise_free_expert_always_reaches_goal(scenes):
    scene = get_scene(scenes, "tworoom")
    policy = make_policy("tworoom", action_noise=0.0, repeat_prob=0.0)
    rng = np.random.default_rng(1)
    assert all(rollout(scene, policy, rng, 100)[4] for _ in range(30))


def _other_room_task(scene, rng):
    while True:
        start, goal = scene.sample_task(rng)
        if (start[0] > WALL_X) != (goal[0] > WALL_X) and abs(goal[0] - WALL_X) > 20:
            return start, goal


def test_tworoom_expert_crosses_the_door(scenes):
    scene, policy = get_scene(scenes, "tworoom"), make_policy("tworoom")
    rng = np.random.default_rng(2)
    crossed = []
    band = (DOOR_Y - DOOR_HALF - DOOR_MARGIN, DOOR_Y + DOOR_HALF + DOOR_MARGIN)
    for _ in range(20):
        start, goal, states, _, _ = rollout(scene, policy, rng, 100, _other_room_task(scene, rng))
        side = states[:, 0] > WALL_X
        goal_side = goal[0] > WALL_X
        crossed.append(bool(np.any(side == goal_side)))
        for k in np.flatnonzero(side[1:] != side[:-1]):  # every crossing goes through the door band
            assert band[0] <= states[k + 1, 1] <= band[1] or band[0] <= states[k, 1] <= band[1]
    assert np.mean(crossed) >= 0.7  # measured 17/20


def test_tworoom_action_repeat(scenes):
    scene = get_scene(scenes, "tworoom")
    policy = make_policy("tworoom", repeat_prob=0.5)
    actions = rollout(scene, policy, np.random.default_rng(4), 100)[3]
    repeats = np.mean(np.all(actions[1:] == actions[:-1], axis=1))
    assert 0.35 <= repeats <= 0.65
    plain = rollout(scene, make_policy("tworoom"), np.random.default_rng(4), 100)[3]
    assert np.mean(np.all(plain[1:] == plain[:-1], axis=1)) <= 0.15  # 0.05 plus clipped corners


# -- Push-T ------------------------------------------------------------------------------------------
@pytest.mark.heavy
def test_pusht_expert_moves_and_turns_the_tee(scenes):
    scene, policy = get_scene(scenes, "pusht"), make_policy("pusht")
    rng = np.random.default_rng(0)
    disp, rot, reached = [], [], []
    for _ in range(20):
        _, _, states, _, ok = rollout(scene, policy, rng, 200)
        disp.append(np.linalg.norm(states[-1, 2:4] - states[0, 2:4]))
        rot.append(abs(float(wrap_angle(states[-1, 4] - states[0, 4]))))
        reached.append(ok)
    disp, rot = np.array(disp), np.array(rot)
    assert np.median(disp) > 30.0 and np.median(rot) > 0.2  # measured 156 px, 1.76 rad
    assert np.mean(disp > 30.0) >= 0.7 and np.mean(rot > 0.2) >= 0.7  # measured 100 %, 95 %
    assert np.mean(reached) >= 0.4  # measured 80 %


def test_pusht_expert_walks_around_the_tee(scenes):
    """Noise-free, a pusher on the wrong side walks around the T before it pushes it toward the goal."""
    scene = get_scene(scenes, "pusht")
    policy = make_policy("pusht", noise=0.0)
    # The T at the centre, bar on top (y 256-286 px), the pusher above it; the goal T is 60 px higher,
    # so every useful contact faces down, on the far side of the T.
    start = np.array([256.0, 180.0, 256.0, 256.0, 0.0, 0.0, 0.0])
    goal = np.array([100.0, 100.0, 256.0, 196.0, 0.0, 0.0, 0.0])
    _, _, states, _, _ = rollout(scene, policy, np.random.default_rng(0), 40, (start, goal))
    moved = np.flatnonzero(np.any(np.abs(states[:, 2:5] - start[2:5]) > 1e-6, axis=1))
    assert len(moved) and states[moved[0], 1] > 286.0  # first touch from below the bar
    assert states[-1, 3] < 256.0 - 15.0  # and the T went up


@pytest.mark.heavy
def test_pusht_expert_with_noise_max_mixes_clean_and_noisy_episodes(scenes):
    """Each episode draws its noise std in [noise, noise_max]; the step noise follows that level."""
    scene = get_scene(scenes, "pusht")
    clean = make_policy("pusht", noise=0.0)
    mixed = make_policy("pusht", noise=0.0, noise_max=0.6)
    rng = np.random.default_rng(3)
    levels, spread = [], []
    for _ in range(12):
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        mixed.reset(scene, rng)
        clean.reset(scene, rng)
        levels.append(mixed.episode_noise)
        # the same state, with and without the episode's noise: the difference is the noise alone
        spread.append(np.std([mixed.act(scene, rng) - clean.act(scene, rng) for _ in range(200)]))
    levels, spread = np.array(levels), np.array(spread)
    assert levels.min() >= 0.0 and levels.max() <= 0.6 and levels.max() - levels.min() > 0.2
    # clipping to [-1, 1] shrinks the largest levels a little
    assert np.corrcoef(levels, spread)[0, 1] > 0.95 and np.all(spread <= levels + 0.03)
    with pytest.raises(ValueError, match="noise_max must be >= noise"):
        make_policy("pusht", noise=0.2, noise_max=0.1)


def test_pusht_expert_without_noise_max_keeps_its_random_stream(scenes):
    """A collection of the default expert is unchanged by the noise_max option (no extra draw)."""
    scene = get_scene(scenes, "pusht")
    a = rollout(scene, make_policy("pusht"), np.random.default_rng(5), 30)[3]
    b = rollout(scene, make_policy("pusht", noise=0.1, noise_max=None), np.random.default_rng(5), 30)[3]
    np.testing.assert_array_equal(a, b)


def test_make_policy_refuses_an_argument_the_policy_does_not_take():
    with pytest.raises(ValueError, match="takes no argument 'noise'.*action_noise"):
        make_policy("tworoom", noise=0.5)


# -- Reacher -----------------------------------------------------------------------------------------
def test_reacher_actions_uniform(scenes):
    scene = get_scene(scenes, "reacher")
    actions = rollout(scene, make_policy("reacher"), np.random.default_rng(0), 200)[3]
    assert abs(actions.mean()) < 0.1 and 0.28 < actions.var() < 0.38  # U(-1, 1): mean 0, variance 1/3
    assert actions.min() < -0.95 and actions.max() > 0.95


# -- Cube --------------------------------------------------------------------------------------------
@pytest.mark.heavy
def test_cube_oracle_reaches_target(scenes):
    scene, policy = get_scene(scenes, "cube"), make_policy("cube", retarget=False)
    rng = np.random.default_rng(0)
    reached, final = [], []
    for _ in range(20):
        _, goal, states, _, ok = rollout(scene, policy, rng, 200)
        reached.append(ok)
        final.append(scene.success(states[-1], goal))
    assert np.mean(reached) >= 0.8 and np.mean(final) >= 0.8  # measured 20/20 and 20/20


@pytest.mark.heavy
def test_cube_play_oracle_moves_the_cube_between_tasks(scenes):
    """ogbench's generator gives a new target after every plan, so the cube keeps moving all episode."""
    scene, policy = get_scene(scenes, "cube"), make_policy("cube")
    rng = np.random.default_rng(0)
    solved, goals = [], []
    for _ in range(10):
        start, goal, states, _, _ = rollout(scene, policy, rng, 200)
        cube = states[:, 14:17]
        solved.append(np.mean(np.linalg.norm(cube[25:] - cube[:-25], axis=1) <= 0.04))
        goals.append(policy.tasks)
        assert not np.array_equal(scene.goal_state, goal)  # the scene's goal follows the current task
    assert np.mean(goals) >= 2.5
    assert 0.25 <= np.mean(solved) <= 0.55  # measured 0.387 over 20 episodes; one task per episode: 0.686


def test_cube_oracle_leaves_global_numpy_rng_alone(scenes):
    scene, policy = get_scene(scenes, "cube"), make_policy("cube")
    np.random.seed(1234)
    expected = np.random.random()
    np.random.seed(1234)
    rollout(scene, policy, np.random.default_rng(0), 5)
    assert np.random.random() == expected
