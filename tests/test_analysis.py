"""Analysis tools: paired statistics, latent probes, CLS attention rollout, and the encoder they read."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_config
from scipy import stats as sps

from torchrl_pcjepa.analysis.attention import (attention_rollout, cls_attention_map, points_attention,
                                               token_cover)
from torchrl_pcjepa.analysis.probe import (PROPERTIES, encode_rows, episode_splits, probe_rows,
                                           property_values, run_probes)
from torchrl_pcjepa.analysis.stats import paired_comparison
from torchrl_pcjepa.cli import main
from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import PointJEPA, load_world_model, save_world_model
from torchrl_pcjepa.models.encoder import PointEncoder
from torchrl_pcjepa.models.grouping import group

# --------------------------------------------------------------------------------------------------
# paired statistics

A10 = [88, 84, 90, 82, 86, 92, 80, 86, 88, 84]
B10 = [86, 85, 84, 80, 88, 86, 78, 82, 90, 80]


def test_paired_t_test_and_interval_equal_scipy():
    r = paired_comparison(A10, B10)
    ref = sps.ttest_rel(A10, B10)
    ci = ref.confidence_interval(0.95)
    assert r.t == pytest.approx(ref.statistic, rel=1e-12)
    assert r.p_ttest == pytest.approx(ref.pvalue, rel=1e-10)
    assert r.ci95 == pytest.approx((ci.low, ci.high), rel=1e-12)
    assert r.diff == pytest.approx(np.mean(A10) - np.mean(B10)) and r.df == 9


def _t4_cdf(t):
    """Student's t CDF with 4 degrees of freedom, in closed form."""
    x = t * t / 4
    return 0.5 + 3 / 8 * t / math.sqrt(1 + x) * (1 - t * t / (12 * (1 + x)))


def test_tost_equals_a_hand_computation():
    a, b = [80, 84, 90, 76, 86], [78, 85, 86, 75, 80]  # differences 2, -1, 4, 1, 6
    mean, sd = 2.4, math.sqrt(29.2 / 4)
    se = sd / math.sqrt(5)
    p_low = 1 - _t4_cdf((mean + 10) / se)  # H0: Δ <= -10
    p_high = _t4_cdf((mean - 10) / se)     # H0: Δ >= +10
    r = paired_comparison(a, b, margin=10)
    assert r.p_tost == pytest.approx(max(p_low, p_high), rel=1e-9)
    assert r.p_tost == pytest.approx(0.0016319827736, rel=1e-9)
    # a margin inside the interval cannot be established: both the direction and the size matter
    tight = paired_comparison(a, b, margin=2)
    assert tight.p_tost == pytest.approx(_t4_cdf((mean - 2) / se), rel=1e-9) and tight.p_tost > 0.05


def test_degenerate_inputs_follow_scipy_or_are_refused():
    same = paired_comparison([50, 60, 70], [50, 60, 70])
    assert math.isnan(same.p_ttest) and same.p_tost == 0.0  # no difference on any seed
    shifted = paired_comparison([52, 62, 72], [50, 60, 70])
    assert shifted.p_ttest == sps.ttest_rel([52, 62, 72], [50, 60, 70]).pvalue == 0.0
    with pytest.raises(ValueError, match="at least 2 seeds"):
        paired_comparison([50], [40])
    with pytest.raises(ValueError, match="equally long"):
        paired_comparison([50, 60], [40, 50, 60])
    with pytest.raises(ValueError, match="margin must be positive"):
        paired_comparison([50, 60], [40, 50], margin=0)


# --------------------------------------------------------------------------------------------------
# latent probes


@pytest.fixture(scope="module")
def reacher_data(tmp_path_factory):
    from torchrl_pcjepa.data.collect import collect

    folder = tmp_path_factory.mktemp("analysis") / "reacher"
    collect("reacher", 3, folder, workers=2, max_steps=60, progress=False)
    return folder


@pytest.fixture(scope="module")
def reacher_ckpt(reacher_data):
    torch.manual_seed(0)
    model = PointJEPA(tiny_config("reacher")).eval()
    return save_world_model(reacher_data.parent / "model", model, [0.0, 0.0], [1.0, 1.0])


@pytest.mark.heavy
def test_splits_hold_whole_episodes_in_72_8_20_proportion(reacher_data):
    s = episode_splits(np.repeat(np.arange(100), 7), seed=3)
    assert [int(s[k].sum()) // 7 for k in ("train", "val", "test")] == [72, 8, 20]
    ds = open_dataset(reacher_data)
    rows = probe_rows(ds, 10)
    assert (ds.frames["step"][rows] % 10 == 0).all() and len(rows) == 3 * 7  # steps 0, 10, ..., 60
    ep = ds.frames["episode"][rows].numpy()
    s = episode_splits(ep)
    seen = [set(ep[s[k]]) for k in ("train", "val", "test")]
    assert all(len(x) == 1 for x in seen) and set.union(*seen) == set(ep)  # one each, disjoint
    assert (s["train"] ^ s["val"] ^ s["test"]).all()
    with pytest.raises(ValueError, match="at least 3 episodes"):
        episode_splits(np.array([0, 0, 1, 1]))


@pytest.mark.heavy
def test_properties_read_the_state_layouts():
    v = property_values("reacher", np.array([[0.0, np.pi / 2, 0.3, -0.4]]), np.arange(6.0)[None])
    assert np.allclose(v["joint angles (headings)"], [[1, 0, 0, 1]])
    assert v["joint velocities"].tolist() == [[0.3, -0.4]] and v["fingertip position"].tolist() == [[3, 4, 5]]
    qpos = np.zeros(41)
    qpos[17:21] = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]  # a quarter turn about z: looks unturned
    yaw = property_values("cube", qpos[None], np.zeros((1, 3)))["cube yaw, mod 90° (heading of 4·yaw)"]
    assert np.allclose(yaw, [[1, 0]])
    assert set(PROPERTIES) == {"tworoom", "pusht", "reacher", "cube"}
    from envs import make_scene

    pusht, state = make_scene("pusht"), np.array([300.0, 200.0, 250.0, 260.0, 2.5, 0.0, 0.0])
    pusht.set_state(state)
    block = pusht._block
    centre = property_values("pusht", state[None], np.zeros((1, 9)))["block centre of mass"]
    assert np.allclose(centre, [tuple(block.local_to_world(block.center_of_gravity))])
    assert np.isclose(np.linalg.norm(centre - state[2:4]), 45.0)  # from the body origin
    with pytest.raises(ValueError, match="no probe properties"):
        property_values("pong", np.zeros((1, 2)), np.zeros((1, 3)))


def test_probes_recover_a_linear_latent_and_not_shuffled_ones(reacher_data):
    ds = open_dataset(reacher_data)
    rows = probe_rows(ds, 1)  # every frame: 61 training frames for 12 property values
    fr = ds.frames[torch.as_tensor(rows)]
    values = property_values("reacher", fr["state"].numpy(), fr["target"].numpy())
    truth = np.concatenate(list(values.values()), 1)
    latents = truth @ np.random.default_rng(0).normal(size=(truth.shape[1], 32))
    splits = episode_splits(fr["episode"].numpy())
    for r in run_probes(latents, values, splits, epochs=5):
        assert r.linear_r2 > 0.999 and r.linear_mse < 1e-3 * np.var(values[r.property]), r
    shuffled = latents[np.random.default_rng(1).permutation(len(latents))]
    for r in run_probes(shuffled, values, splits, epochs=20):
        assert r.linear_r2 < 0.1 and r.mlp_r2 < 0.1, r


def test_mlp_probe_decodes_what_is_held_but_not_linearly():
    # the latent holds an angle linearly; its heading (cos, sin) is then a nonlinear read-out
    rng = np.random.default_rng(0)
    angle = rng.uniform(-np.pi, np.pi, 1200)
    latents = angle[:, None] * rng.normal(size=(1, 16)) + 0.01 * rng.normal(size=(1200, 16))
    values = {"heading": np.stack([np.cos(angle), np.sin(angle)], 1)}
    r = run_probes(latents, values, episode_splits(np.repeat(np.arange(60), 20)), epochs=60)[0]
    assert r.linear_r2 < 0.6 and r.mlp_r2 > 0.95, r


def test_probe_command_writes_its_table_and_resumes_from_its_cache(reacher_data, reacher_ckpt, tmp_path,
                                                                     capsys):
    out = tmp_path / "probe"
    args = ["probe", "--ckpt", str(reacher_ckpt), "--data", str(reacher_data), "--out", str(out),
            "--mlp-epochs", "5", "--batch-size", "8"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for p in PROPERTIES["reacher"]:
        assert f"| {p.name} | {p.unit} |" in printed
    assert (out / "probe.md").read_text().strip() in printed
    assert (out / "probe.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_rows = (out / "probe.csv").read_text().splitlines()
    assert csv_rows[0].startswith("property,unit,dims,linear_mse,linear_r2") and len(csv_rows) == 5
    record = json.loads((out / "probe.json").read_text())
    assert record["versions"]["torch"] == torch.__version__ and not Path(record["checkpoint"]).is_absolute()
    assert not Path(record["data"]).is_absolute() and len(record["dataset_meta_sha256"]) == 64
    assert [r["property"] for r in record["results"]] == [p.name for p in PROPERTIES["reacher"]]

    cached = out / "latents" / "00000000.npy"
    kept = cached.stat().st_mtime_ns
    assert main(args) == 0
    assert cached.stat().st_mtime_ns == kept  # read back, not encoded again
    ds = open_dataset(reacher_data)
    cloud = ranges_to_cloud(ds.frames["ranges"][probe_rows(ds, 10)[:1]], ds.directions())
    with torch.no_grad():
        z = load_world_model(reacher_ckpt).model.encode(cloud).numpy()
    assert np.allclose(np.load(cached)[:1], z, atol=1e-6)  # the model's latent (up to batch rounding)

    other = PointJEPA(tiny_config("reacher")).eval()
    ckpt2 = save_world_model(tmp_path / "other", other, [0.0, 0.0], [1.0, 1.0])
    assert main(["probe", "--ckpt", str(ckpt2), "--data", str(reacher_data), "--out", str(out)]) == 2
    assert "caches latents of another run (different checkpoint_sha256)" in capsys.readouterr().err


def test_latent_cache_resumes_after_a_kill(reacher_data, reacher_ckpt, tmp_path):
    ds, model = open_dataset(reacher_data), load_world_model(reacher_ckpt).model
    rows = probe_rows(ds, 10)
    key = {"checkpoint_sha256": "x"}
    whole = encode_rows(model, ds, rows, tmp_path, key, batch_size=3, progress=False, chunk=8)
    chunks = sorted(tmp_path.glob("*.npy"))
    assert [len(np.load(c)) for c in chunks] == [8, 8, 5]
    kept = chunks[0].stat().st_mtime_ns
    chunks[1].unlink()  # killed after the first chunk; a temporary file may be left behind
    (tmp_path / "00000008.npy.tmp").write_bytes(b"partial")
    again = encode_rows(model, ds, rows, tmp_path, key, batch_size=5, progress=False, chunk=8)
    assert chunks[0].stat().st_mtime_ns == kept and np.allclose(again, whole, atol=1e-6)
    with pytest.raises(ValueError, match="different checkpoint_sha256, rows, rows_sha1"):
        encode_rows(model, ds, rows[:-1], tmp_path, {"checkpoint_sha256": "y"}, chunk=8)


def test_probe_refuses_a_model_of_another_scene(reacher_data, tmp_path, capsys):
    ckpt = save_world_model(tmp_path / "tw", PointJEPA(tiny_config("tworoom")), [0.0, 0.0], [1.0, 1.0])
    assert main(["probe", "--ckpt", str(ckpt), "--data", str(reacher_data), "--out", str(tmp_path)]) == 2
    assert "trained on scene 'tworoom', the dataset is 'reacher'" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# the encoder the attention is read from


def _fixed_encoder():
    """The tiny Two-Room encoder with weights drawn from numpy, independent of torch's initialisers."""
    enc = PointEncoder(tiny_config("tworoom").encoder)
    rng = np.random.default_rng(7)
    with torch.no_grad():
        for _, p in enc.named_parameters():
            p.copy_(torch.from_numpy(rng.standard_normal(p.shape) * 0.3))
    return enc.eval()


def _fixed_clouds():
    rng = np.random.default_rng(3)
    cloud = (rng.uniform(-1, 1, (2, 600, 3)) * [1.5, 1.5, 0.2] + [4.29, 0, 0.29]).astype(np.float32)
    cloud[:, ::7] = -1  # misses
    return torch.from_numpy(cloud)


def test_encoder_latents_are_those_checkpoints_were_trained_with(tmp_path):
    enc = _fixed_encoder()
    with torch.no_grad():
        z = enc(_fixed_clouds())
    # recorded with the encoder the running trainings save: a change here breaks their checkpoints
    assert np.allclose(z[:, :6].numpy(), [
        [0.3906393349170685, -0.8711272478103638, 0.4192720055580139, -0.4553060829639435,
         0.12549272179603577, -1.255226492881775],
        [0.3392776846885681, -0.6100462675094604, 0.3952983021736145, -0.5387389659881592,
         0.5633002519607544, -1.454385757446289]], atol=1e-5, rtol=0)
    jepa = PointJEPA(tiny_config("tworoom")).eval()
    jepa.encoder.load_state_dict(enc.state_dict())
    card = save_world_model(tmp_path / "m", jepa, [0.0, 0.0], [1.0, 1.0])
    loaded = load_world_model(card).model
    with torch.no_grad():
        assert torch.equal(loaded.encode(_fixed_clouds()), jepa.encode(_fixed_clouds()))
        assert torch.equal(loaded.encoder(_fixed_clouds()), z)


def test_attention_weights_come_from_the_forward_computation():
    enc = _fixed_encoder()
    clouds = _fixed_clouds()
    z, w = enc.attention_weights(clouds)
    cfg = enc.cfg
    assert w.shape == (2, cfg.depth, cfg.heads, 1 + cfg.tokens, 1 + cfg.tokens)
    assert torch.allclose(w.sum(-1), torch.ones(()), atol=1e-5)
    with torch.no_grad():
        assert torch.allclose(z, enc(clouds), atol=1e-5)


# --------------------------------------------------------------------------------------------------
# attention rollout and maps


def test_rollout_is_the_product_of_head_averaged_residual_attention():
    w = torch.softmax(torch.randn(1, 2, 3, 4, 4, generator=torch.Generator().manual_seed(0)), -1)
    a = [(w[0, i].mean(0) + torch.eye(4)) / 2 for i in range(2)]  # rows of A + I sum to 2
    r = (a[1] @ a[0]).double()
    expected = r[0, 1:] / r[0, 1:].sum()
    assert torch.allclose(attention_rollout(w)[0], expected)
    # a trunk whose CLS attends only to token 2, everywhere, puts all the weight there
    hard = torch.zeros(1, 3, 2, 4, 4)
    hard[..., :, 2] = 1
    assert attention_rollout(hard)[0].tolist() == pytest.approx([0, 1, 0])


def test_map_puts_a_tokens_weight_on_the_points_of_its_ball():
    g = torch.Generator().manual_seed(0)
    near = torch.rand(40, 3, generator=g) * 0.05                      # one ball of 40 points...
    far = torch.rand(25, 3, generator=g) * 0.05 + torch.tensor([3.0, 0, 0])  # ...and another of 25
    cloud = torch.cat([near, torch.full((5, 3), -1.0), far])[None]     # rays 45..69 are the far ball
    cover = token_cover(cloud, tokens=2, radius=0.2)
    balls = [set(c) for c in cover[0].tolist()]
    assert sorted(map(sorted, balls)) == [list(range(40)), list(range(45, 70))]
    far_token = [i for i, b in enumerate(balls) if 45 in b][0]
    onehot = np.eye(2)[far_token][None]
    m = points_attention(onehot, cover, cloud.shape[1])[0]
    assert m.sum() == pytest.approx(1) and np.allclose(m[45:], 1 / 25) and (m[:45] == 0).all()


def test_maps_sum_to_one_and_lie_on_points_the_tokens_read():
    from torchrl_pcjepa import make_env

    jepa = PointJEPA(tiny_config("tworoom")).eval()
    env = make_env("tworoom", seed=0)
    clouds = torch.stack([env.reset()["point_cloud"] for _ in range(2)])
    m = cls_attention_map(jepa, clouds)
    assert m["points"].shape == (2, clouds.shape[1]) and np.allclose(m["points"].sum(1), 1)
    c = jepa.encoder.cfg
    _, drawn = group(clouds, c.tokens, c.radius, c.group_size, jepa.encoder.eval_seed)
    for b in range(2):
        inside = np.zeros(clouds.shape[1], bool)
        inside[m["cover"][b].ravel()] = True
        assert (m["points"][b][~inside] == 0).all() and (m["points"][b][inside] > 0).all()
        assert (clouds[b][~inside] == -1).all(-1).sum() < (~inside).sum()  # some returns are in no ball
        # token k's ball holds the very points the encoder's token k read
        for k in range(c.tokens):
            ball = clouds[b][np.unique(m["cover"][b, k])]
            assert (drawn[b, k][:, None] == ball[None]).all(-1).any(1).all()
    jepa.train()
    calls = int(jepa.encoder.calls)
    with pytest.raises(ValueError, match="eval mode"):
        cls_attention_map(jepa, clouds)
    assert int(jepa.encoder.calls) == calls  # a training run's ball-query draws are left as they were


def test_token_cover_refuses_an_all_miss_scan():
    with pytest.raises(ValueError, match="all-miss scan"):
        token_cover(torch.full((1, 10, 3), -1.0), tokens=2, radius=0.1)


def test_part_of_the_degrade_sweep_keeps_clean_first_and_refuses_unknown_names(capsys):
    from torchrl_pcjepa.analysis.degrade import CONDITIONS, select_conditions

    assert [c.slug for c in select_conditions(["dropout50pct-both", "noise0.25pct-obs"])] == [
        "clean", "noise0.25pct-obs", "dropout50pct-both"]
    assert select_conditions([c.slug for c in reversed(CONDITIONS)]) == CONDITIONS
    with pytest.raises(ValueError, match="unknown condition.*noise25pct-obs.*the sweep's are clean"):
        select_conditions(["noise25pct-obs"])
    assert main(["degrade", "--ckpt", "x.json", "--data", "d", "--conditions", "noise1pct-obs"]) == 2
    assert "unknown condition(s) noise1pct-obs" in capsys.readouterr().err


@pytest.mark.heavy
def test_degrade_sweeps_the_conditions_on_the_same_lists(reacher_data, reacher_ckpt, tmp_path, capsys):
    import json

    from torchrl_pcjepa.analysis.degrade import CONDITIONS, Condition, degrade
    from torchrl_pcjepa.evaluate import EvalConfig

    assert [c.name for c in CONDITIONS[1:3]] == ["noise 0.25 %, observation", "noise 0.5 %, observation"]
    assert len(CONDITIONS) == 9 and len({c.slug for c in CONDITIONS}) == 9
    conditions = [CONDITIONS[0], Condition("dropout 50 %", dropout=0.5, scope="both")]
    cfg = EvalConfig(seeds=(0, 1), episodes=1)
    rows = degrade(reacher_ckpt, reacher_data, tmp_path / "d", cfg, progress=False, conditions=conditions)
    assert [r["condition"] for r in rows] == ["clean", "dropout 50 %, observation + goal"]
    assert rows[1]["relative_percent"] == pytest.approx(100 * rows[1]["mean"] / rows[0]["mean"], nan_ok=True)
    tasks = {json.loads((tmp_path / "d" / c.slug / "results.json").read_text())["identity"]["tasks_sha256"]
             for c in conditions}
    assert len(tasks) == 1
    assert (tmp_path / "d" / "degrade.png").read_bytes()[:4] == b"\x89PNG"
    table = (tmp_path / "d" / "degrade.md").read_text()
    assert "| dropout 50 %, observation + goal |" in table
    # the paper's Table 3 cell for this scene, model and condition stands beside ours
    assert rows[1]["paper"] == 92.3 and table.rstrip().endswith("| 92.3 % |") and "clean 80.4 %" in table
    assert main(["eval", "--ckpt", str(reacher_ckpt), "--data", str(reacher_data), "--seeds", "0,1",
                 "--episodes", "1", "--dropout", "0.5", "--scope", "both", "--out", str(tmp_path / "e")]) == 0
    again = json.loads((tmp_path / "e" / "results.json").read_text())
    assert again["per_seed"] == json.loads((tmp_path / "d" / conditions[1].slug / "results.json")
                                           .read_text())["per_seed"]  # the same seeds reproduce exactly
    with pytest.raises(ValueError, match="first condition must be the clean run"):
        degrade(reacher_ckpt, reacher_data, tmp_path / "x", cfg, conditions=conditions[1:])


@pytest.mark.heavy
def test_the_results_table_keeps_rows_whose_evaluations_are_gone(tmp_path):
    script = Path(__file__).resolve().parents[1] / "scripts" / "results.py"
    kept = [{"scene": "tworoom", "model": "tworoom-vox-wm-cpu.json", "kind": "vox-wm", "ours": 82.0,
             "ours_sd": 22.0, "random": 26.0, "random_sd": 25.0, "diff": 56.0, "ci95": [34.9, 77.1],
             "p": "< 0.001", "seeds": 10, "episodes": 5, "solve": 26.82}]
    (tmp_path / "rows.json").write_text(json.dumps(kept))
    env = {**os.environ, "MPLBACKEND": "Agg"}
    out = tmp_path / "new" / "folder"  # --out need not exist yet
    subprocess.run([sys.executable, str(script), "--keep", str(tmp_path / "rows.json"), "--out", str(out)],
                   check=True, env=env, capture_output=True)
    table = (out / "results_table.md").read_text().splitlines()
    assert table[2].startswith("| Two-Room | `tworoom-vox-wm-cpu.json` | 82.0 ± 22.0 |") and "< 0.001" in table[2]
    assert json.loads((out / "results_rows.json").read_text()) == kept
    assert (out / "results.png").stat().st_size > 0
    empty = subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], env=env, capture_output=True, text=True)
    assert empty.returncode == 2 and "nothing to tabulate" in empty.stderr
    # scene by scene in the paper's order, shipped models before measured ones
    cube = {**kept[0], "scene": "cube", "model": "cube-point-lewm-cpu.json", "kind": "point-lewm"}
    measured = {**kept[0], "model": "measured/tworoom-old.json", "shipped": False}
    (tmp_path / "rows.json").write_text(json.dumps([cube, measured, kept[0]]))
    subprocess.run([sys.executable, str(script), "--keep", str(tmp_path / "rows.json"), "--out", str(out)],
                   check=True, env=env, capture_output=True)
    assert [r["model"] for r in json.loads((out / "results_rows.json").read_text())] == [
        "tworoom-vox-wm-cpu.json", "measured/tworoom-old.json", "cube-point-lewm-cpu.json"]


def test_results_plot_labels_tell_two_cards_of_one_scene_and_model_apart():
    import importlib.util

    spec = importlib.util.spec_from_file_location("results_script", Path(__file__).resolve().parents[1] / "scripts" / "results.py")
    results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results)
    row = {"scene": "pusht", "kind": "point-lewm"}
    assert results._variant({**row, "model": "measured/pusht-point-lewm-cpu-256-tokens.json"}) == " (256 tokens)"
    assert results._variant({**row, "model": "measured/pusht-point-lewm-cpu.json"}) == ""


@pytest.mark.heavy
def test_plan_check_replays_the_data_actions_to_the_goal_it_scores_against(reacher_data, reacher_ckpt):
    """The check plays candidates in the simulator from the dataset's start state; the dataset's own
    actions must land on its goal frame (a recorded float32 state restarts the arm within
    millimetres of the recorded run), far nearer than random candidates, or its real costs are off;
    the start's latent cost it prints is the scale those costs are read against."""
    import re

    script = Path(__file__).resolve().parents[1] / "scripts" / "plan_check.py"
    run = subprocess.run([sys.executable, str(script), str(reacher_ckpt), "--data", str(reacher_data),
                          "--pairs", "2", "--candidates", "3"], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    summary = run.stdout.split("reacher, 2 pairs x 5 candidates (medians):")[1]
    data = float(re.search(r"data's actions: .*target distance ([0-9.]+)", summary).group(1))
    rand = float(re.search(r"random candidates' target distance ([0-9.]+)", summary).group(1))
    assert data < 0.02 and data < rand / 3
    # The data's actions end on the goal's scan, so their real latent cost is far under the start's.
    data_cost = float(re.search(r"data's actions: .*real latent cost ([0-9.e+-]+)", summary).group(1))
    start = re.search(r"start's latent cost ([0-9.e+-]+), target distance ([0-9.]+)", summary)
    assert data_cost < float(start.group(1)) / 3 and data < float(start.group(2))


@pytest.mark.heavy
def test_noise_shift_measures_each_degradation_against_the_clean_start_and_goal(reacher_data, reacher_ckpt):
    """The clean row is the baseline: no shift, and its "goal degraded too" ratio compares the clean
    goal with itself (1); every degradation row holds a positive shift and a positive ratio."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "noise_shift.py"
    run = subprocess.run([sys.executable, str(script), str(reacher_ckpt), "--data", str(reacher_data),
                          "--pairs", "4", "--offset", "10"], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    rows = {line.split(" | ")[1]: [float(x) for x in line.rstrip(" |").split(" | ")[2:]]
            for line in run.stdout.splitlines() if line.startswith(f"| {reacher_ckpt}")}
    assert list(rows) == ["none", "noise 0.25 %", "noise 0.5 %", "dropout 25 %", "dropout 50 %"]
    assert rows["none"][0] == 0 and rows["none"][2] == 1
    assert all(shift > 0 and both > 0 for shift, _, both in list(rows.values())[1:])


@pytest.mark.heavy
def test_oracle_plan_searches_in_the_simulator_and_replays_the_data_to_its_goal(reacher_data, reacher_ckpt):
    """With the simulator as its dynamics, a search on the target distance must end nearer the goal
    than the start, and the dataset's own actions must reach the goal by the scene's success rule
    (the pairs' goal is where those actions lead): else the script's success column is not the
    protocol's."""
    import re

    script = Path(__file__).resolve().parents[1] / "scripts" / "oracle_plan.py"
    run = subprocess.run([sys.executable, str(script), str(reacher_ckpt), "--data", str(reacher_data),
                          "--pairs", "2", "--samples", "16", "--iterations", "2", "--elites", "4"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    row = lambda name: re.search(rf"\| {re.escape(name)} \|\s*([0-9.]*)\s*\| ([0-9.]+) \|", run.stdout).groups()  # noqa: E731
    assert row("the data's own actions")[0] == "100.0" and float(row("the data's own actions")[1]) < 0.02
    start = float(row("(the start)")[1])
    assert float(row("target")[1]) < start and row("latent")[0] in {"0.0", "50.0", "100.0"}
    # Costs on the state need no scan: the search runs without raycasts and reports only them.
    run = subprocess.run([sys.executable, str(script), str(reacher_ckpt), "--data", str(reacher_data),
                          "--pairs", "2", "--samples", "16", "--iterations", "2", "--elites", "4",
                          "--costs", "target", "margin", "--replans", "2"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    assert "| latent |" not in run.stdout and float(row("target")[1]) < start
    assert row("margin")[0] in {"0.0", "50.0", "100.0"}


@pytest.mark.heavy
def test_action_info_bounds_the_decoder_by_what_the_state_change_holds(tmp_path):
    """A noise-free Two-Room expert walks straight at its waypoint, so 25 steps' displacement gives
    their actions whole but where it turns at the door (most windows of the long episodes that hold
    25 steps); the benchmark's noisy expert (std 2.0) leaves nearly all of them unknown. The
    script's number is the decoder's error on z-scored actions, as the training log reports it."""
    import re

    from torchrl_pcjepa.data.collect import collect

    collect("tworoom", 100, tmp_path / "clean", workers=1, progress=False, policy_kwargs={"action_noise": 0.0})
    collect("tworoom", 30, tmp_path / "noisy", workers=1, progress=False)
    script = Path(__file__).resolve().parents[1] / "scripts" / "action_info.py"
    run = subprocess.run([sys.executable, str(script), str(tmp_path / "clean"), str(tmp_path / "noisy"),
                          "--mlp-steps", "200"], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    clean, noisy = (float(x) for x in re.findall(r"tworoom +position change +([0-9.]+)", run.stdout))
    assert clean < 0.5 and noisy > 0.8, run.stdout


@pytest.mark.heavy
def test_state_to_latent_finds_what_a_latent_is_a_function_of(tmp_path):
    """Latents made of the fingertip's position alone are explained by that view and not by the
    joint velocities: the script's R² is over the latent's dimensions, from the named state view."""
    import re

    from torchrl_pcjepa.data.collect import collect

    collect("reacher", 24, tmp_path / "data", workers=2, max_steps=60, progress=False)
    ds = open_dataset(tmp_path / "data")
    rows = probe_rows(ds, 2)
    tip = ds.frames["target"][torch.as_tensor(rows)].numpy()[:, 3:6].astype(np.float64)
    mix = np.random.default_rng(0).normal(size=(3, 16))
    latents = np.tanh((tip - tip.mean(0)) / tip.std(0) @ mix)
    (tmp_path / "probe" / "latents").mkdir(parents=True)
    np.save(tmp_path / "probe" / "latents" / "00000000.npy", latents.astype(np.float32))
    script = Path(__file__).resolve().parents[1] / "scripts" / "state_to_latent.py"
    run = subprocess.run([sys.executable, str(script), str(tmp_path / "probe"), "--data", str(tmp_path / "data"),
                          "--every", "2"], capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    r2 = {name: float(v) for name, v in re.findall(r"\| ([a-z ()]+) \| (-?[0-9.]+) \|", run.stdout)}
    assert r2["fingertip position"] > 0.9 and r2["joint velocities"] < 0.5, run.stdout
    wrong = subprocess.run([sys.executable, str(script), str(tmp_path / "probe"), "--data", str(tmp_path / "data")],
                           capture_output=True, text=True)
    assert wrong.returncode != 0 and "not the same run" in wrong.stderr


@pytest.mark.heavy
def test_raised_tokens_read_the_two_room_agent_better_than_all_tokens(tmp_path):
    """The Two-Room agent is the only raised thing that moves: the mean centre code of the tokens
    over it tracks the agent, the mean over every token (mostly floor) much less."""
    import re

    from torchrl_pcjepa.data.collect import collect

    collect("tworoom", 30, tmp_path / "data", workers=2, max_steps=60, progress=False)
    card = Path(__file__).resolve().parents[1] / "checkpoints" / "tworoom-point-lewm-cpu.json"
    script = Path(__file__).resolve().parents[1] / "scripts" / "raised_tokens.py"
    run = subprocess.run([sys.executable, str(script), str(card), "--data", str(tmp_path / "data"), "--every", "3"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    every, raised = (float(v) for v in re.findall(r"\| (?:every token|tokens with [^|]+) \| (-?[0-9.]+) \|", run.stdout))
    assert raised > 0.4 and raised > every + 0.2, run.stdout


@pytest.mark.heavy
def test_the_supervised_encoder_saves_a_card_a_predictor_stage_starts_from(tmp_path):
    """`supervised_ceiling.py --out` writes a model whose latent is the one its head read; a frozen-
    encoder stage starts from it and keeps that encoder, so the planner can be asked about it, and
    every card trained from it says that its latent was fitted to the state, also after a resume."""
    from torchrl_pcjepa.data.collect import collect
    from torchrl_pcjepa.train import train

    collect("reacher", 6, tmp_path / "data", workers=2, max_steps=40, progress=False)
    script = Path(__file__).resolve().parents[1] / "scripts" / "supervised_ceiling.py"
    run = subprocess.run([sys.executable, str(script), "--data", str(tmp_path / "data"), "--steps", "2",
                          "--batch-size", "8", "--every", "2", "--out", str(tmp_path / "sup")],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    assert "| fingertip position |" in run.stdout
    saved = load_world_model(tmp_path / "sup.json")
    assert saved.card["step"] == 2 and "fingertip position" in saved.card["supervised_state"]
    cfg = saved.model.cfg
    cfg.train.frozen_encoder, cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = True, 2, 1, 4
    train(cfg, tmp_path / "data", tmp_path / "stage", init_from=tmp_path / "sup.json", progress=False,
          monitor_pairs=0, monitor_episodes=0, max_steps=1)
    stage = load_world_model(tmp_path / "stage" / "model.json")
    before, after = saved.model.state_dict(), stage.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith(("encoder.", "projector.")))
    assert stage.card["supervised_state"] == saved.card["supervised_state"]
    # the resumed run's cards, with no --init-from given, still say so
    train(cfg, tmp_path / "data", tmp_path / "stage", resume=True, progress=False, monitor_pairs=0,
          monitor_episodes=0)
    resumed = load_world_model(tmp_path / "stage" / "model.json").card
    assert resumed["step"] == 2 and resumed["supervised_state"] == saved.card["supervised_state"]


def test_probe_curves_draws_every_run_it_is_given(tmp_path, monkeypatch):
    """Eight runs, more than the marker styles: each one is drawn in every panel."""
    import importlib.util

    import matplotlib.axes

    runs = []
    for i in range(8):
        run = tmp_path / f"run{i}"
        run.mkdir()
        (run / "model.json").write_text(json.dumps({"config": {"train": {"batch_size": 32}}}))
        rows = [{"step": s, "probe_agent position": 0.1 * i, "probe_block angle (heading)": 0.0}
                for s in (250, 500)]
        (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        runs.append(f"R{i}={run}")
    drawn = []
    plot = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot",
                        lambda self, *a, **kw: drawn.append(kw.get("label")) or plot(self, *a, **kw))
    spec = importlib.util.spec_from_file_location(
        "probe_curves", Path(__file__).resolve().parents[1] / "scripts" / "probe_curves.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setattr(sys, "argv", ["probe_curves.py", *runs, "--properties", "agent position",
                                      "block angle (heading)", "--out", str(tmp_path / "curves.png")])
    script.main()
    assert sorted(drawn) == sorted([f"R{i}" for i in range(8)] * 2)
    assert (tmp_path / "curves.png").stat().st_size > 0
