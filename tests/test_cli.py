import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from envs import make_scene
from torchrl_pcjepa.cli import main


def test_render_writes_a_png(tmp_path):
    out = tmp_path / "scan.png"
    assert main(["render", "tworoom", "pusht", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_stats_prints_our_numbers_beside_the_paper(capsys):
    assert main(["stats", "tworoom", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "| tworoom | 20 |" in out and "ground %" in out


@pytest.mark.heavy
def test_unknown_scene_is_named():
    r = subprocess.run([sys.executable, "-m", "torchrl_pcjepa.cli", "render", "pong"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "valid names" in r.stderr


def _eval_output(folder, per_seed, seeds=(1, 25, 35), episodes=50, data="/data/cube", scene="cube"):
    """A pcjepa eval output folder as evaluate() writes it: results.json and the journal header."""
    import json

    folder.mkdir()
    config = {"seeds": list(seeds), "episodes": episodes, "goal_offset": 25, "budget": 50,
              "planner": "ours", "policy": "mpc", "receding": 5}
    (folder / "results.json").write_text(json.dumps({
        "scene": scene, "checkpoint": f"/runs/{folder.name}/model.json", "config": config,
        "seeds": list(seeds), "solved_at_start_percent": 4.0, "per_seed": list(per_seed),
        "mean": sum(per_seed) / len(per_seed), "sd": 0.0, "episodes": episodes * len(seeds),
        "solve_seconds_mean": 0.5}))
    (folder / "episodes.jsonl").write_text(json.dumps({"scene": scene, "data": data, "checkpoint": None,
                                                       "config": config}) + "\n")
    return folder


def test_compare_of_two_degrade_sweeps_pairs_each_models_share_of_its_own_clean_success(tmp_path, capsys):
    import json

    from scipy import stats

    sweeps = {"lewm": ([80, 100, 90], [40, 60, 45]), "pdj": ([50, 40, 60], [25, 30, 30])}
    for name, (clean, noisy) in sweeps.items():
        (tmp_path / name).mkdir()
        _eval_output(tmp_path / name / "clean", clean, scene="tworoom")
        _eval_output(tmp_path / name / "noise0.25pct-obs", noisy, scene="tworoom")
        model = {"lewm": "point-lewm", "pdj": "point-delta-jepa"}[name]
        (tmp_path / name / "degrade.json").write_text(json.dumps({"model": model}))
    _eval_output(tmp_path / "lewm" / "dropout25pct-obs", [80, 90, 85], scene="tworoom")  # not in both: left out
    assert main(["compare", str(tmp_path / "lewm"), str(tmp_path / "pdj")]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| noise 0.25 %, observation |"))
    share_a, share_b = [50.0, 60.0, 50.0], [50.0, 75.0, 50.0]
    p = stats.ttest_rel(share_a, share_b).pvalue
    assert row.startswith("| noise 0.25 %, observation | 48.3 | 28.3 | 53.3 | 58.3 | -5.0 [")
    assert f"| {p:.3f} |" in row and row.endswith("| 80.2 / 42.8 |")  # the paper's Table 3 shares
    assert "dropout" not in out
    # a share of a clean success of zero is undefined: refused, naming the folder
    (tmp_path / "zero").mkdir()
    _eval_output(tmp_path / "zero" / "clean", [0, 40, 60], scene="tworoom")
    _eval_output(tmp_path / "zero" / "noise0.25pct-obs", [0, 20, 30], scene="tworoom")
    assert main(["compare", str(tmp_path / "lewm"), str(tmp_path / "zero")]) == 2
    assert "no clean success has no share" in capsys.readouterr().err


def test_compare_reports_the_paired_tests(tmp_path, capsys):
    from scipy import stats

    a = _eval_output(tmp_path / "lewm", [70, 62, 66])
    b = _eval_output(tmp_path / "djepa", [84, 80, 86])
    assert main(["compare", str(a), str(b / "results.json")]) == 0
    out = capsys.readouterr().out
    p = stats.ttest_rel([70, 62, 66], [84, 80, 86]).pvalue
    assert "| -17.3 |" in out and f"| {p:.3f} |" in out and "TOST p (±10)" in out
    assert "A and B differ" in out and "A is 17.3 points worse" in out
    assert "Equivalence within ±10 points is not established" in out
    assert main(["compare", str(a), str(b), "--margin", "30", "--plot", str(tmp_path / "ab.png")]) == 0
    assert "Equivalent within ±30 points" in capsys.readouterr().out
    assert (tmp_path / "ab.png").read_bytes()[:4] == b"\x89PNG"


def test_compare_pairs_by_seed_and_refuses_other_lists(tmp_path, capsys):
    a = _eval_output(tmp_path / "a", [70, 62, 66])
    shuffled = _eval_output(tmp_path / "b", [66, 70, 62], seeds=(35, 1, 25))  # the same runs, reordered
    assert main(["compare", str(a), str(shuffled)]) == 0
    assert "| +0.0 |" in capsys.readouterr().out
    others = {"seeds: [1, 25, 35] vs [1, 25, 36]": dict(seeds=(1, 25, 36)),
              "episodes per seed: 50 vs 20": dict(episodes=20),
              "dataset: /data/cube vs /data/cube-again": dict(data="/data/cube-again"),
              "scene: cube vs reacher": dict(scene="reacher")}
    for i, (named, kwargs) in enumerate(others.items()):
        c = _eval_output(tmp_path / f"c{i}", [60, 60, 60], **kwargs)
        assert main(["compare", str(a), str(c)]) == 2
        err = capsys.readouterr().err
        assert "different start-goal lists" in err and named in err, err
    assert main(["compare", str(a), str(tmp_path / "nowhere")]) == 2
    assert "no pcjepa eval results" in capsys.readouterr().err


def test_attention_draws_the_rollout_beside_the_view(tmp_path, capsys):
    import torch
    from conftest import tiny_config

    from torchrl_pcjepa.models import PointJEPA, save_world_model

    torch.manual_seed(0)
    ckpt = save_world_model(tmp_path / "model", PointJEPA(tiny_config("tworoom")), [0.0, 0.0], [1.0, 1.0])
    out = tmp_path / "attn.png"
    assert main(["attention", "--ckpt", str(ckpt), "--out", str(out), "--seed", "1"]) == 0
    assert "of the CLS attention lies on the moving entities" in capsys.readouterr().out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 50_000
    assert main(["attention", "--ckpt", str(ckpt), "--env", "reacher", "--out", str(out)]) == 2
    assert "trained on scene 'tworoom', the env is 'reacher'" in capsys.readouterr().err


def test_attention_averages_its_shares_over_start_states(tmp_path, capsys):
    import json

    import torch
    from conftest import tiny_config

    from torchrl_pcjepa.analysis.attention import attention_figure
    from torchrl_pcjepa.models import PointJEPA, save_world_model

    torch.manual_seed(0)
    ckpt = save_world_model(tmp_path / "model", PointJEPA(tiny_config("tworoom")), [0.0, 0.0], [1.0, 1.0])
    one = attention_figure(ckpt, tmp_path / "one.png", seed=4)
    assert not (tmp_path / "one.json").exists()
    assert main(["attention", "--ckpt", str(ckpt), "--out", str(tmp_path / "many.png"), "--seed", "4",
                 "--starts", "3"]) == 0
    assert "means over 3 start states" in capsys.readouterr().out
    s = json.loads((tmp_path / "many.json").read_text())
    assert [r["seed"] for r in s["per_start"]] == [4, 5, 6]
    # the first start is the one a single scan with that seed reads; the others are other states
    assert s["per_start"][0]["moving_attention"] == pytest.approx(one["moving_attention"])
    assert len({tuple(r["state"]) for r in s["per_start"]}) == 3
    assert s["moving_attention"] == pytest.approx(np.mean([r["moving_attention"] for r in s["per_start"]]))
    assert s["versions"]["torch"] == torch.__version__ and s["weights_sha256"]
    with pytest.raises(SystemExit) as exit_:
        main(["attention", "--ckpt", str(ckpt), "--starts", "0"])
    assert exit_.value.code == 2 and "--starts" in capsys.readouterr().err


def test_bad_counts_are_refused_before_anything_is_created(tmp_path, capsys):
    import pytest

    for argv, named in ((["collect", "tworoom", "--episodes", "0", "--out", str(tmp_path / "d")], "--episodes"),
                        (["collect", "tworoom", "--episodes", "2", "--workers", "0", "--out", str(tmp_path / "d")],
                         "--workers"),
                        (["train", "--model", "point-lewm", "--data", "x", "--out", str(tmp_path / "r"),
                          "--batch-size", "0"], "--batch-size"),
                        (["train", "--model", "point-lewm", "--data", "x", "--out", str(tmp_path / "r"),
                          "--max-steps", "-1"], "--max-steps"),
                        (["eval", "--data", "x", "--policy", "random", "--episodes", "two"], "--episodes"),
                        (["collect", "pusht", "--episodes", "2", "--policy", "0.6", "--out", str(tmp_path / "d")],
                         "expected KEY=VALUE")):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2 and named in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
    # a policy argument the scene's policy does not take is named, and nothing is created
    assert main(["collect", "pusht", "--episodes", "2", "--policy", "noise_top=0.6", "--out", str(tmp_path / "d")]) == 2
    assert "takes no argument 'noise_top'" in capsys.readouterr().err and not any(tmp_path.iterdir())
    from torchrl_pcjepa.cli import build_parser

    args = build_parser().parse_args(["collect", "pusht", "--episodes", "2", "--out", "d",
                                      "--policy", "noise_max=0.6", "--policy", "commit=8"])
    assert dict(args.policy) == {"noise_max": 0.6, "commit": 8}


@pytest.mark.heavy
def test_eval_output_folders_do_not_collide(tmp_path, capsys, monkeypatch):
    from torchrl_pcjepa.data.collect import collect

    data = collect("reacher", 2, tmp_path / "reacher", max_steps=30, progress=False)
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "--data", str(data.folder), "--policy", "random", "--seeds", "2", "--episodes", "2"]) == 0
    assert "results in eval/reacher-random" in capsys.readouterr().out
    assert main(["eval", "--data", str(data.folder), "--seeds", "2", "--episodes", "2"]) == 2
    assert "--policy mpc needs --ckpt" in capsys.readouterr().err
    from torchrl_pcjepa.cli import _eval_out, build_parser

    args = build_parser().parse_args(["eval", "--data", "d", "--ckpt", "runs/tworoom/best.json",
                                      "--dropout", "0.25", "--scope", "both"])
    assert _eval_out(args) == str(Path("eval") / "tworoom-best-dropout0.25-both")
    args = build_parser().parse_args(["eval", "--data", "d", "--ckpt", "checkpoints/cube-point-lewm-cpu.json",
                                      "--planner", "mppi"])
    assert _eval_out(args) == str(Path("eval") / "cube-point-lewm-cpu-mppi")


@pytest.mark.heavy
def test_user_mistakes_get_one_line_and_no_traceback(tmp_path, capsys):
    import pytest

    from torchrl_pcjepa.data.collect import collect

    data = collect("reacher", 1, tmp_path / "d", max_steps=30, progress=False)
    meta = data.folder / "meta.json"
    good = meta.read_bytes()
    for content, named in ((b"\x89\xff\x00binary", "meta.json is truncated or corrupt"),
                           (b"[1, 2]", "meta.json is not a dataset description"),
                           (good.replace(b'"rows"', b'"rowz"'), "meta.json is malformed")):
        meta.write_bytes(content)
        assert main(["eval", "--data", str(data.folder), "--policy", "random", "--seeds", "1"]) == 2
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err and err.count("\n") == 1, err
    meta.write_bytes(good)
    train = ["train", "--data", str(data.folder), "--out", str(tmp_path / "r"), "--frozen-encoder"]
    assert main([*train, "--model", "point-lewm"]) == 2
    err = capsys.readouterr().err
    assert "name the model whose encoder to freeze" in err and "Traceback" not in err, err
    with pytest.raises(SystemExit, match="--frozen-encoder applies to the point models"):
        main([*train, "--model", "vox-wm"])
    blocked = tmp_path / "a-file"  # an output folder that cannot be made, whoever runs the tests
    blocked.write_text("")
    assert main(["eval", "--data", str(data.folder), "--policy", "random", "--seeds", "1", "--episodes", "1",
                 "--out", str(blocked / "e")]) == 2
    err = capsys.readouterr().err
    assert "a-file" in err and "Traceback" not in err


def test_a_training_run_names_the_rule_that_chose_its_best_checkpoint(tmp_path):
    from torchrl_pcjepa.cli import train_summary

    (tmp_path / "best.json").write_text("{}")
    row = {"step": 40, "open_loop_error": 0.3}
    assert "best by open-loop error on the validation pairs" in train_summary(row, tmp_path, 0)
    assert "best by simulated planning success, then open-loop error" in train_summary(row, tmp_path, 8)
    (tmp_path / "best.json").unlink()
    assert "best by" not in train_summary(row, tmp_path, 8)


def test_progress_into_a_log_is_not_a_flood_of_updates():
    import io
    import time

    from torchrl_pcjepa.progress import progress_bar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    redraws = {}
    for name, stream in (("log", io.StringIO()), ("terminal", Terminal())):
        for _ in progress_bar(range(30), file=stream):
            time.sleep(0.02)
        redraws[name] = stream.getvalue().count("\r")
    assert redraws["log"] <= 2 < 4 <= redraws["terminal"], redraws  # the opening and final lines only


def test_the_comparison_plot_title_fits_and_the_legend_hides_no_bar(tmp_path):
    import matplotlib.pyplot as plt

    from torchrl_pcjepa.analysis.stats import comparison_figure, load_eval, paired_comparison

    a = load_eval(_eval_output(tmp_path / "a", [40, 40], seeds=(1, 25), episodes=10, scene="tworoom"))
    b = load_eval(_eval_output(tmp_path / "b", [10, 30], seeds=(1, 25), episodes=10, scene="tworoom"))
    from torchrl_pcjepa.analysis.stats import paired_rates

    fig = comparison_figure(a, b, paired_comparison(*paired_rates(a, b)))
    fig.canvas.draw()
    ax = fig.axes[0]
    title, frame, legend = ax.title.get_window_extent(), fig.bbox, ax.get_legend().get_window_extent()
    plot_area = ax.get_window_extent()
    plt.close(fig)
    assert frame.x0 <= title.x0 and title.x1 <= frame.x1 and title.y1 <= frame.y1
    assert legend.y1 <= plot_area.y0 and frame.y0 <= legend.y0  # under the bars, inside the figure


def test_every_option_of_every_command_says_what_it_does():
    import argparse

    from torchrl_pcjepa.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    silent = [f"{name} {act.option_strings or act.dest}" for name, p in sub.choices.items() for act in p._actions
              if not act.help and not isinstance(act, argparse._HelpAction)]
    assert silent == []


@pytest.mark.heavy
def test_train_tokens_and_predictor_depth_set_the_point_model(tmp_path, monkeypatch):
    import pytest

    import torchrl_pcjepa.train
    from torchrl_pcjepa.data.collect import collect

    data = collect("reacher", 1, tmp_path / "d", max_steps=30, progress=False)
    seen = {}

    def record(cfg, *args, **kwargs):  # stands in for training: only the configuration is checked
        seen["cfg"] = cfg
        return {}

    monkeypatch.setattr(torchrl_pcjepa.train, "train", record)
    argv = ["train", "--model", "point-lewm", "--data", str(data.folder), "--out", str(tmp_path / "r")]
    assert main(argv) == 0 and seen.pop("cfg").encoder.tokens == 64  # the CPU preset's, for Reacher
    assert main([*argv, "--tokens", "256"]) == 0 and seen.pop("cfg").encoder.tokens == 256
    with pytest.raises(SystemExit, match="--tokens applies to the point models"):
        main([*argv[:2], "vox-wm", *argv[3:], "--tokens", "256"])
    assert main(argv) == 0 and seen.pop("cfg").predictor.depth == 3  # the CPU preset's
    assert main([*argv, "--predictor-depth", "6"]) == 0 and seen.pop("cfg").predictor.depth == 6
    with pytest.raises(SystemExit, match="--predictor-depth applies to the point models"):
        main([*argv[:2], "vox-wm", *argv[3:], "--predictor-depth", "6"])
    with pytest.raises(SystemExit, match="--encoder-from applies to the point models"):
        main([*argv[:2], "vox-wm", *argv[3:], "--encoder-from", "x.json"])
    assert main(argv) == 0 and seen.pop("cfg").encoder.ground is None  # the paper: every return
    assert main([*argv, "--min-height", "0.03"]) == 0
    enc = seen.pop("cfg").encoder
    scene = make_scene("reacher")
    plane = data.sensor(scene.model).ground_plane(scene.model, scene.ground_geoms[0])
    assert enc.min_height == 0.03 and enc.ground == plane  # the dataset sensor's floor
    with pytest.raises(SystemExit, match="--min-height must be a height"):
        main([*argv, "--min-height", "-0.1"])
    with pytest.raises(SystemExit, match="--min-height applies to the point models"):
        main([*argv[:2], "vox-wm", *argv[3:], "--min-height", "0.03"])


def test_the_target_table_reads_each_world_models_heads_beside_the_papers_columns(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "goal_table", Path(__file__).resolve().parents[1] / "scripts" / "goal_table.py")
    goal_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(goal_table)
    ref = _eval_output(tmp_path / "cloud", [80, 84, 82])
    rnd = _eval_output(tmp_path / "random", [44, 46, 48])
    for i, head in enumerate(("mlp", "shortcut", "mlp-z", "shortcut-z")):
        _eval_output(tmp_path / f"cube-point-delta-jepa-target-{head}", [70 + i, 72 + i, 74 + i])
        _eval_output(tmp_path / f"cube-target-{head}", [60, 62, 64])  # an earlier Point-LeWM run's name
    text = goal_table.table("cube", tmp_path, ref, rnd, model="point-delta-jepa")
    assert "paper (Point-Delta-JEPA) %" in text
    assert "| MLP | ✗ | 72.0 ± 0.0 | -10.0 [" in text and text.splitlines()[2].endswith("| 72.0 |")
    assert "| *goal cloud* (reference) | | 82.0 ± 0.0 | | | | 84.2 |" in text
    # 10 points below the goal cloud sits on the margin: TOST cannot say it matches
    assert "| MLP | ✗ | 72.0 ± 0.0 | -10.0 [-15.0, -5.0] | 0.013 | 0.500 | 72.0 |" in text
    # a Point-LeWM table falls back to the folders earlier runs wrote
    assert "| MLP | ✗ | 62.0 ± 0.0 |" in goal_table.table("cube", tmp_path, ref, rnd)
    # heads not evaluated yet keep their rows and the paper's cells
    _eval_output(tmp_path / "tworoom-point-lewm-target-mlp-10x50", [81, 83, 82])
    partial = goal_table.table("tworoom", tmp_path, ref, rnd, suffix="-10x50").splitlines()
    assert partial[2].startswith("| MLP | ✗ | 82.0 ± 0.0 | +0.0 [-2.5, +2.5] | 1.000 | 0.002 |") and partial[2].endswith("| 87.4 |")
    assert partial[3] == "| Shortcut | ✗ | not evaluated yet | | | | 87.6 |"
