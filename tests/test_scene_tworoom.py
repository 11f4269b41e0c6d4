"""Two-Room scene: which starts exist, and actions beyond the action space."""

from __future__ import annotations

import numpy as np
import pytest

from envs.tworoom import TwoRoom

GOAL = np.array([60.0, 100.0])


@pytest.fixture
def scene():
    return TwoRoom()


@pytest.mark.parametrize("start", [
    [14.0, 14.0], [210.0, 210.0], [14.0, 209.0],  # the benchmark draws starts in [14, 209]^2
    [112.0, 49.0], [112.0, 33.25], [112.0, 64.75],  # in the door band, edges included
    [99.5, 150.0], [124.5, 150.0],  # where a blocked move leaves the agent, beside the wall
])
def test_starts_the_benchmark_can_produce_are_accepted(scene, start):
    scene.reset_to(np.array(start), GOAL)
    assert np.array_equal(scene.get_state(), start)


@pytest.mark.parametrize("start", [[500.0, 500.0], [-40.0, 100.0], [100.0, 13.9], [210.5, 100.0]])
def test_starts_outside_the_arena_are_refused(scene, start):
    scene.reset_to(np.array([50.0, 100.0]), GOAL)
    with pytest.raises(ValueError, match=r"outside the arena: the agent's centre must lie in \[14, 210\] px"):
        scene.reset_to(np.array(start), GOAL)
    assert np.array_equal(scene.get_state(), [50.0, 100.0])  # the refusal left the scene alone


@pytest.mark.parametrize("start", [[112.0, 150.0], [100.5, 20.0], [123.9, 64.8], [112.0, 33.0]])
def test_starts_inside_the_wall_are_refused(scene, start):
    with pytest.raises(ValueError, match=r"inside the central wall at x = 112 ± 5 px, outside the door"):
        scene.set_state(np.array(start))


def test_goals_inside_the_wall_are_accepted(scene):
    # The benchmark draws goals anywhere in [14, 209]^2, the wall included.
    scene.reset_to(np.array([50.0, 100.0]), np.array([112.0, 150.0]))
    assert np.array_equal(scene.goal_state, [112.0, 150.0])


def test_no_step_leaves_the_arena_or_enters_the_wall(scene):
    rng = np.random.default_rng(0)
    for _ in range(20):
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        for a in rng.uniform(-1.0, 1.0, size=(100, 2)):
            scene.step(a)
            scene.set_state(scene.get_state())  # every state a step reaches is one a start may take


def test_out_of_range_actions_act_as_clipped(scene):
    def after(action):
        scene.reset_to(np.array([50.0, 100.0]), GOAL)
        scene.step(np.array(action))
        return scene.get_state()

    assert np.array_equal(after([1000.0, -3.0]), after([1.0, -1.0]))
    assert np.array_equal(after([1000.0, 0.0]), [55.0, 100.0])
