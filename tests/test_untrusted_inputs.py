"""What the project reads from disk (cards, datasets, caches, eval outputs) is checked as untrusted
input, and what it writes is whole or absent: one line that names the file and the problem."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import SafetensorError
from torch import nn

from torchrl_pcjepa import make_env
from torchrl_pcjepa.atomic import WriteError, atomic_write
from torchrl_pcjepa.cli import main
from torchrl_pcjepa.data.dataset import DatasetError, DatasetWriter, open_dataset, row_template
from torchrl_pcjepa.data.latents import CacheError, encode_rows
from torchrl_pcjepa.models import CheckpointError, PointJEPA, load_world_model, save_world_model
from torchrl_pcjepa.models.cards import card_digest, seal_card
from torchrl_pcjepa.models.target import TargetConfig, TargetHead, TargetHeadError, load_target_head, save_target_head
from torchrl_pcjepa.models.token_wm import TokenWorldModel, fit_canonical_frame, register_backbone, token_preset
from torchrl_pcjepa.versions import RECORDED_PACKAGES, package_versions

from conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# fixtures: a tiny point model, a frozen-wm model and a dataset of synthetic Two-Room frames


@pytest.fixture(scope="module")
def point_card(tmp_path_factory):
    torch.manual_seed(0)
    return save_world_model(tmp_path_factory.mktemp("wm") / "m", PointJEPA(tiny_config()).eval(),
                            [0.0, 0.0], [1.0, 1.0], step=1)


def _frozen_model():
    scans = torch.rand(2, 300, 3) * 4 - 2
    cfg = token_preset("cpu", "tworoom", "frozen-wm", backbone="tiny_net:build", backbone_features=8)
    return TokenWorldModel(fit_canonical_frame(cfg, scans), backbone=nn.Linear(3, 8))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three 30-frame episodes of random states and positive ranges, written as collect writes them."""
    env = make_env("tworoom")
    folder = tmp_path_factory.mktemp("data") / "tworoom"
    w = DatasetWriter.create(folder, env, planned_episodes=3, capacity=90, origin="test")
    rng = np.random.default_rng(0)
    for e in range(3):
        td = row_template(env.scene.state_dim, env.scene.action_dim, env.scene.target_dim, env.sensor.num_rays, 30)
        td["state"] = torch.from_numpy(np.stack([env.scene.sample_task(rng)[0] for _ in range(30)]))
        td["action"] = torch.from_numpy(rng.uniform(-1, 1, (30, 2)).astype(np.float32))
        td["ranges"] = torch.from_numpy(rng.uniform(1, 4, (30, env.sensor.num_rays)).astype(np.float32))
        td["episode"], td["step"] = torch.full((30,), e), torch.arange(30)
        td["is_first"][0] = td["is_last"][-1] = True
        w.append(td, False)
    w.finalize()
    return folder


def _copy(dataset, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(dataset, dst)
    return dst


def _edit_meta(folder: Path, **changes) -> None:
    meta = json.loads((folder / "meta.json").read_text())
    meta.update(changes)
    (folder / "meta.json").write_text(json.dumps(meta))


def _edit_card(card: Path, dst: Path, seal: bool = False, **changes) -> Path:
    """A copy of ``card`` with ``changes`` (dotted keys; ``_DELETE`` removes one) beside its weights."""
    body = json.loads(card.read_text())
    weights = body["weights"]
    for key, value in changes.items():
        *path, last = key.split(".")
        node = body
        for k in path:
            node = node[k]
        if value is _DELETE:
            del node[last]
        else:
            node[last] = value
    dst.write_text(json.dumps(seal_card(body) if seal else body))
    if card.parent != dst.parent:
        shutil.copy(card.with_name(weights), dst.with_name(weights))
    return dst


_DELETE = object()


# --------------------------------------------------------------------------------------------------
# 1. a card names no code


@pytest.mark.parametrize("spec", ["evilmod:build", "sys:exit"])
def test_a_frozen_wm_card_never_imports_what_it_names(tmp_path, monkeypatch, spec):
    card = save_world_model(tmp_path / "f", _frozen_model(), [0.0, 0.0], [1.0, 1.0])
    evil = _edit_card(card, tmp_path / "evil.json", seal=True, **{"config.tokens.backbone": spec})
    (tmp_path / "evilmod.py").write_text(f"open({str(tmp_path / 'ran')!r}, 'w').write('ran')\n"
                                         "def build():\n    raise SystemExit(0)\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(CheckpointError, match=f"backbone '{spec}' is not registered"):
        load_world_model(evil)
    assert not (tmp_path / "ran").exists() and "evilmod" not in sys.modules


def test_a_frozen_wm_card_takes_its_backbone_from_the_caller_or_the_registry(tmp_path):
    model = _frozen_model()
    card = save_world_model(tmp_path / "f", model, [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(CheckpointError, match="register_backbone"):
        load_world_model(card)
    assert load_world_model(card, backbone=nn.Linear(3, 8)).card["model"] == "frozen-wm"
    register_backbone("tiny_net:build", lambda: nn.Linear(3, 8))
    assert load_world_model(card).model.latent_dim == model.latent_dim


# --------------------------------------------------------------------------------------------------
# 2. a card is verified as a whole


@pytest.mark.parametrize("edit", [{"config.encoder.tokens": 16}, {"config.encoder.heads": 4},
                                  {"config.encoder.radius": 0.5}, {"config.encoder.group_size": 4},
                                  {"config.encoder.scale": 2.0}, {"config.predictor.context": 1},
                                  {"scene": "cube"}, {"step": 99}, {"weights_sha256": _DELETE},
                                  {"card_sha256": _DELETE}])
def test_an_edited_card_is_refused_unless_trusted(point_card, tmp_path, edit):
    edited = _edit_card(point_card, tmp_path / "e.json", **edit)
    with pytest.raises(CheckpointError, match="card_sha256"):
        load_world_model(edited)


@pytest.mark.parametrize("edit, match", [
    ({"config.predictor.heads": 4}, r"shape \(.*\), the card's configuration builds"),
    ({"config.encoder.width": 48}, "shape"),
    ({"config.encoder.heads": 3}, "does not build a point-lewm model"),
    ({"action_mean": ["0", "0"]}, "lists of numbers"),
    ({"weights": 123}, "'weights' must be a string"),
    ({"weights": "../m.safetensors"}, "outside its folder"),
    ({"workspace": _DELETE}, "lacks the entry 'workspace'"),
    ({"config.predictor": _DELETE}, "lacks its 'predictor' entry"),
    ({"config.train.batch_size": "64"}, "config.train.batch_size must be a whole number"),
    ({"config.encoder.centre": [0.0, 0.0]}, "list of 3 values"),
    ({"config.encoder.scale": 2.0}, "workspace.scale is 1.77, its configuration says 2.0"),
    ({"context": 2}, "context is 2, its configuration says 3"),
    ({"model": "vox-wm"}, "architecture"),
])
def test_a_trusted_card_is_still_checked_against_its_weights(point_card, tmp_path, edit, match):
    edited = _edit_card(point_card, tmp_path / "e.json", **edit)
    with pytest.raises(CheckpointError, match=match):
        load_world_model(edited, trust=True)


def test_weights_without_their_hash_need_trust_and_must_be_finite(tmp_path):
    from safetensors.torch import save_file

    jepa = PointJEPA(tiny_config())
    card = save_world_model(tmp_path / "m", jepa, [0.0, 0.0], [1.0, 1.0])
    state = {k: v.clone() for k, v in jepa.state_dict().items()}
    next(v for v in state.values() if v.is_floating_point()).fill_(float("nan"))
    save_file(state, str(tmp_path / "m.safetensors"))
    body = json.loads(card.read_text())
    body["weights_bytes"] = (tmp_path / "m.safetensors").stat().st_size
    del body["weights_sha256"]
    card.write_text(json.dumps(seal_card(body)))
    with pytest.raises(CheckpointError, match="no weights_sha256"):
        load_world_model(card)
    with pytest.raises(CheckpointError, match="non-finite"):
        load_world_model(card, trust=True)


def test_every_committed_card_verifies():
    listed = subprocess.run(["git", "ls-files", "*.json"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    cards = [ROOT / p for p in listed if p.startswith("checkpoints/")]
    kinds = {}
    for path in cards:
        body = json.loads(path.read_text())
        kinds[path] = body.get("format")
        if body.get("format") in ("torchrl-pcjepa-world-model", "torchrl-pcjepa-target-head"):
            assert body.get("card_sha256") == card_digest(body), path
            if body["format"] == "torchrl-pcjepa-world-model" and (path.with_name(body["weights"])).exists():
                load_world_model(path)
    assert sum(k == "torchrl-pcjepa-world-model" for k in kinds.values()) >= 7


def test_a_saved_card_records_its_package_versions(point_card):
    body = json.loads(point_card.read_text())
    assert body["versions"] == package_versions() and set(body["versions"]) == set(RECORDED_PACKAGES)
    assert body["card_sha256"] == card_digest(body)


# --------------------------------------------------------------------------------------------------
# heads check their world model


def _head(latent=32):
    return TargetHead(TargetConfig(width=32, hidden=64, blocks=1, bands=4), "tworoom", latent, (4.29, 0.0, 0.29), 1.77)


def test_a_head_is_checked_against_its_world_model_and_its_weights(point_card, tmp_path):
    wm = load_world_model(point_card)
    head = _head()
    card = save_target_head(tmp_path / "h", head)  # names no world model
    with pytest.raises(TargetHeadError, match="names no world model"):
        load_target_head(card, wm)
    assert load_target_head(card, trust=True).world_model_sha256 is None
    narrow = _head(latent=16)
    narrow.world_model_sha256 = wm.card["weights_sha256"]
    with pytest.raises(TargetHeadError, match="latents of 16 values, the world model's have 32"):
        load_target_head(save_target_head(tmp_path / "n", narrow), wm)
    head.world_model_sha256 = wm.card["weights_sha256"]
    card = save_target_head(tmp_path / "h", head)
    assert json.loads(card.read_text())["versions"] == package_versions()
    load_target_head(card, wm)
    for edit, match in (({"config.width": 64}, "shape"), ({"config.colour": 1}, "unknown TargetConfig fields"),
                        ({"weights": 123}, "'weights' must be a string"), ({"latent_dim": 16}, "shape")):
        edited = _edit_card(card, tmp_path / "e.json", **edit)
        with pytest.raises(TargetHeadError, match="card_sha256"):
            load_target_head(edited, wm)
        with pytest.raises(TargetHeadError, match=match):
            load_target_head(edited, trust=True)


# --------------------------------------------------------------------------------------------------
# 3, 4. datasets are read-only inputs checked on opening


def test_a_reader_never_writes_the_dataset(dataset, tmp_path):
    folder = _copy(dataset, tmp_path)
    victim = folder / "frames" / "ranges.memmap"
    size = victim.stat().st_size
    with open(victim, "r+b") as f:
        f.truncate(size // 2)
    _edit_meta(folder, files={})
    with pytest.raises(DatasetError, match="lists frame files"):
        open_dataset(folder)
    assert victim.stat().st_size == size // 2  # not grown back with zeros
    before = {p: p.stat().st_mtime_ns for p in dataset.glob("**/*")}
    ds = open_dataset(dataset)
    float(ds.frames["ranges"][:5].sum())
    assert {p: p.stat().st_mtime_ns for p in dataset.glob("**/*")} == before


@pytest.mark.parametrize("changes, match", [
    ({"episodes": [[0, 90, False]]}, "first and last flags"),
    ({"episodes": [[-1, 31, False], [30, 30, False], [60, 30, False]]}, "must follow each other"),
    ({"episodes": [[0, 30, False], [30, 30, False], [60, 35, False]]}, "cover 95 rows"),
    ({"rows": 120}, "more than the 90"),
    ({"episodes": [[0, 30, False], [30, 30, False], [60, "30", False]]}, r"episode 2 is \[60, '30', False\]"),
    ({"num_rays": 99}, "frame column 'ranges'"),
    ({"capacity": 100}, "capacity of 100"),
    ({"files": {"../outside.memmap": 10}}, "lists frame files"),
    ({"action_mean": [0.0, "x"]}, "'action_mean' must be 2 finite numbers"),
])
def test_meta_json_is_checked_against_the_frames(dataset, tmp_path, changes, match):
    folder = _copy(dataset, tmp_path)
    _edit_meta(folder, **changes)
    with pytest.raises(DatasetError, match=match):
        open_dataset(folder)


@pytest.mark.parametrize("what", ["file", "folder"])
def test_symbolic_links_out_of_the_dataset_are_refused(dataset, tmp_path, what):
    folder = _copy(dataset, tmp_path)
    outside = tmp_path / "outside"
    if what == "file":
        shutil.move(folder / "frames" / "ranges.memmap", outside)
        (folder / "frames" / "ranges.memmap").symlink_to(outside)
    else:
        shutil.move(folder / "frames", outside)
        (folder / "frames").symlink_to(outside)
    with pytest.raises(DatasetError, match="symbolic link"):
        open_dataset(folder)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_collecting_into_a_read_only_folder_is_refused(tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    with pytest.raises(DatasetError, match="not writable"):
        DatasetWriter.create(out, make_env("tworoom"), 1, 10, origin="test")
    assert out.is_dir()


# --------------------------------------------------------------------------------------------------
# 5. cache chunks carry their shape and checksum


class _Encoder(nn.Module):
    latent_dim = 6

    def __init__(self, value: float | None = None) -> None:
        super().__init__()
        self.value = value

    def encode(self, clouds):
        z = clouds[..., :2, :].reshape(*clouds.shape[:-2], 6)
        return z if self.value is None else torch.full_like(z, self.value)


@pytest.mark.parametrize("damage, match", [
    (lambda z: np.roll(z, 1, 0), "does not match the shape and SHA-256"),
    (lambda z: np.zeros_like(z), "does not match the shape and SHA-256"),
    (lambda z: z[:, :4].copy(), "does not match the shape and SHA-256"),
    (lambda z: np.full_like(z, np.nan), "does not match the shape and SHA-256"),
])
def test_a_changed_cache_chunk_is_refused(dataset, tmp_path, damage, match):
    ds, rows, cache = open_dataset(dataset), np.arange(40), tmp_path / "cache"
    z = encode_rows(_Encoder(), ds, rows, cache, {"model": "x"}, progress=False, chunk=16)
    chunk = cache / "00000016.npy"
    np.save(chunk, damage(np.load(chunk)))
    with pytest.raises(CacheError, match=match):
        encode_rows(_Encoder(), ds, rows, cache, {"model": "x"}, progress=False, chunk=16)
    chunk.unlink()  # a missing chunk is encoded again
    again = encode_rows(_Encoder(), ds, rows, cache, {"model": "x"}, progress=False, chunk=16)
    assert np.array_equal(again, z)


def test_non_finite_latents_stop_the_encoding(dataset, tmp_path):
    with pytest.raises(FloatingPointError, match="non-finite latents"):
        encode_rows(_Encoder(float("nan")), open_dataset(dataset), np.arange(8), tmp_path / "c", {"m": 1},
                    progress=False)
    assert not list((tmp_path / "c").glob("*.npy"))


# --------------------------------------------------------------------------------------------------
# 6. a full disk


def _half_then_full(path):
    Path(path).write_bytes(b"partial")
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("raised", [OSError(errno.ENOSPC, "No space left on device"),
                                    SafetensorError("Error while serializing: IoError(Os { code: 28, kind: "
                                                    "StorageFull, message: \"No space left on device\" })"),
                                    RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")])
def test_a_full_disk_leaves_the_old_file_and_no_temporary(tmp_path, raised):
    target = tmp_path / "model.safetensors"
    target.write_text("old")

    def write(tmp):
        tmp.write_bytes(b"partial")
        raise raised

    with pytest.raises(WriteError, match=f"cannot write {target}: [Nn]o space left on device"):
        atomic_write(target, write)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]


def test_a_writers_own_bug_is_not_taken_for_a_full_disk(tmp_path):
    with pytest.raises(TypeError):
        atomic_write(tmp_path / "x", lambda tmp: (tmp.write_text("x"), None + 1))
    assert not list(tmp_path.iterdir())


def test_a_full_disk_during_collection_names_the_file(tmp_path, monkeypatch):
    env = make_env("tworoom")
    w = DatasetWriter.create(tmp_path / "d", env, planned_episodes=1, capacity=5, origin="test")

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    td = row_template(env.scene.state_dim, env.scene.action_dim, env.scene.target_dim, env.sensor.num_rays, 5)
    with pytest.raises(WriteError, match=r"cannot write .*\.memmap: No space left on device"):
        w.append(td, False)
    assert w.rows == 0


def test_a_full_disk_at_the_end_of_an_eval_is_one_line_and_no_results(dataset, tmp_path, monkeypatch, capsys):
    real = Path.write_text

    def full(self, text, *args, **kwargs):
        if self.name.startswith("results.json"):
            real(self, text[:10])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    out = tmp_path / "eval"
    code = main(["eval", "--data", str(dataset), "--policy", "random", "--seeds", "1,2", "--episodes", "1",
                 "--out", str(out)])
    err = [x for x in capsys.readouterr().err.splitlines() if "error" in x]  # the rest: the progress bar
    assert code == 2 and len(err) == 1 and f"cannot write {out / 'results.json'}: No space left" in err[0]
    assert not (out / "results.json").exists() and not (out / "results.json.tmp").exists()


# --------------------------------------------------------------------------------------------------
# 8. one line, not a traceback


@pytest.mark.parametrize("argv, match", [
    (["eval", "--data", "x", "--seeds", "99999999999999999999"], "a count takes the first N"),
    (["eval", "--data", "x", "--seeds", "1,99999999999999999999"], "a seed is at most"),
    (["eval", "--data", "x", "--seeds", "1,a"], "non-negative whole numbers"),
])
def test_bad_seeds_are_one_line(argv, match, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


def test_attention_on_a_token_model_is_one_line(tmp_path, capsys):
    card = save_world_model(tmp_path / "f", _frozen_model(), [0.0, 0.0], [1.0, 1.0])
    assert main(["attention", "--ckpt", str(card), "--out", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a frozen-wm model" in err[0]


def test_an_edited_card_is_one_line_from_the_command_line(point_card, dataset, tmp_path, capsys):
    edited = _edit_card(point_card, tmp_path / "e.json", **{"config.encoder.tokens": 16})
    assert main(["probe", "--ckpt", str(edited), "--data", str(dataset), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--trust-card" in err[0]


def _results(folder: Path, seeds, per_seed, **extra) -> Path:
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({
        "scene": "tworoom", "seeds": seeds, "per_seed": per_seed, "data": "/d", "solved_at_start_percent": 0.0,
        "config": {"episodes": 50, "goal_offset": 25, "policy": "random"}, **extra}))
    return folder


def test_compare_pairs_seeds_in_any_order_and_refuses_nan_rates(tmp_path, capsys):
    hashes = {"1": "a", "25": "b", "35": "c"}
    a = _results(tmp_path / "a", [1, 25, 35], [50.0, 60.0, 70.0], tasks_sha256_per_seed=hashes,
                 identity={"tasks_sha256": "x"})
    b = _results(tmp_path / "b", [35, 1, 25], [70.0, 40.0, 60.0], tasks_sha256_per_seed=hashes,
                 identity={"tasks_sha256": "y"})
    assert main(["compare", str(a), str(b)]) == 0
    assert "1: 50/40" in capsys.readouterr().out
    c = _results(tmp_path / "c", [35, 1, 25], [70.0, 40.0, 61.0], tasks_sha256_per_seed={**hashes, "25": "z"})
    assert main(["compare", str(a), str(c)]) == 2
    assert "different start-goal lists" in capsys.readouterr().err
    nan = tmp_path / "nan"
    nan.mkdir()
    (nan / "results.json").write_text(json.dumps({"scene": "tworoom", "seeds": [1, 25], "per_seed": [float("nan")] * 2,
                                                  "config": {}}))
    assert main(["compare", str(nan), str(nan)]) == 2
    assert "success rate of seed 1 is nan" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# versions on record


def test_an_eval_journal_records_versions_and_resumes_under_others(dataset, tmp_path):
    from torchrl_pcjepa.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(seeds=(1, 2), episodes=1, policy="random")
    out = tmp_path / "eval"
    evaluate(dataset, cfg, out=out, progress=False)
    journal = (out / "episodes.jsonl").read_text().splitlines()
    header = json.loads(journal[0])
    assert header["versions"] == package_versions()
    header["versions"] = {"torch": "0.1"}
    (out / "episodes.jsonl").write_text("\n".join([json.dumps(header)] + journal[1:]) + "\n")
    summary = evaluate(dataset, cfg, out=out, progress=False)
    assert summary["versions"] == package_versions()
    assert json.loads((out / "results.json").read_text())["versions"] == package_versions()
    assert set(summary["tasks_sha256_per_seed"]) == {"1", "2"}


@pytest.mark.heavy
def test_degrade_refuses_an_unsealed_card_unless_trusted(point_card, dataset, tmp_path, capsys):
    from torchrl_pcjepa.analysis.degrade import CONDITIONS, degrade
    from torchrl_pcjepa.evaluate import EvalConfig

    edited = _edit_card(point_card, tmp_path / "e.json", step=99)
    argv = ["degrade", "--ckpt", str(edited), "--data", str(dataset), "--seeds", "1", "--episodes", "1",
            "--out", str(tmp_path / "d")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--trust-card" in err[0]
    rows = degrade(edited, dataset, tmp_path / "t", EvalConfig(seeds=(1,), episodes=1), progress=False,
                   conditions=CONDITIONS[:1], trust=True)
    assert [r["kind"] for r in rows] == ["clean"]
