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


def test_start_goal_lists_are_fixed_per_seed_and_25_steps_apart(ds):
    a, b = start_goal_pairs(ds, 0, 20), start_goal_pairs(ds, 0, 20)
    assert np.array_equal(a, b) and not np.array_equal(a, start_goal_pairs(ds, 1, 20))
    ep = ds.frames["episode"]
    assert (ep[a[:, 0]] == ep[a[:, 1]]).all() and (a[:, 1] - a[:, 0] == 25).all()


def test_random_baseline_writes_results(ds, tmp_path):
    s = evaluate(ds.folder, EvalConfig(seeds=2, episodes=4, policy="random"), out=tmp_path / "e",
                 progress=False)
    assert len(s["per_seed"]) == 2 and s["episodes"] == 8 and 0 <= s["mean"] <= 100
    assert json.loads((tmp_path / "e" / "results.json").read_text())["per_seed"] == s["per_seed"]
    assert (tmp_path / "e" / "results.csv").read_text().startswith("seed,success_percent")
    assert (tmp_path / "e" / "success.png").read_bytes()[:4] == b"\x89PNG"
    again = evaluate(ds.folder, EvalConfig(seeds=2, episodes=4, policy="random"), progress=False)
    assert again["per_seed"] == s["per_seed"]


def test_mpc_protocol_runs_with_a_checkpoint(ds, tmp_path):
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("reacher")).eval(),
                            ds.meta.action_mean, ds.meta.action_std)
    s = evaluate(ds.folder, EvalConfig(seeds=1, episodes=1), ckpt=card, progress=False)
    assert s["episodes"] == 1 and s["solve_seconds_mean"] > 0


def test_bad_protocols_are_named(ds, tmp_path):
    card = save_world_model(tmp_path / "m", PointJEPA(tiny_config("tworoom")).eval(), [0, 0], [1, 1])
    with pytest.raises(ValueError, match="trained on scene 'tworoom', the dataset is 'reacher'"):
        evaluate(ds.folder, EvalConfig(seeds=1, episodes=1), ckpt=card, progress=False)
    with pytest.raises(ValueError, match="whole number of 5-step blocks"):
        evaluate(ds.folder, EvalConfig(budget=48, policy="random"), progress=False)
    with pytest.raises(ValueError, match="longer than the budget"):
        evaluate(ds.folder, EvalConfig(budget=20, policy="random"), progress=False)
    with pytest.raises(ValueError, match="needs --ckpt"):
        evaluate(ds.folder, EvalConfig(), progress=False)
