import dataclasses
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import CheckpointError, PointJEPA, load_world_model, preset, save_world_model
from torchrl_pcjepa.models.cards import seal_card
from torchrl_pcjepa.models.objectives import sigreg

from conftest import condition, tiny_config as tiny


@pytest.fixture(scope="module")
def clouds():
    env = make_env("tworoom", seed=0)
    return torch.stack([env.reset()["point_cloud"] for _ in range(4)])


def test_paper_preset_has_the_paper_sizes():
    jepa = PointJEPA(preset("paper", "cube", "point-lewm", action_size=5))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(jepa.encoder) == pytest.approx(5.5e6, rel=0.02)
    assert count(jepa.predictor) == pytest.approx(10.8e6, rel=0.01)
    c = jepa.cfg
    assert (c.encoder.tokens, c.encoder.radius, c.encoder.scale) == (512, 0.03, 0.75)
    assert (c.predictor.heads, c.predictor.head_dim, c.predictor.mlp, c.predictor.context) == (16, 64, 2048, 3)


def test_encoder_ignores_point_order_and_sentinels(clouds):
    enc = PointJEPA(tiny()).eval().encoder
    cloud = clouds[0]
    perm = cloud[torch.randperm(cloud.shape[0], generator=torch.Generator().manual_seed(1))]
    padded = torch.cat([cloud, -torch.ones(500, 3)])
    with torch.no_grad():
        z = enc(cloud)
        torch.testing.assert_close(enc(perm), z, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(enc(padded), z, atol=1e-5, rtol=1e-5)


def test_latent_moves_when_the_agent_moves_a_centimetre():
    env = make_env("tworoom")
    enc = PointJEPA(preset("paper", "tworoom")).eval().encoder  # 256 balls: the agent is covered
    with torch.no_grad():
        a = enc(env.cloud_of(np.array([160.0, 150.0])))  # in the room the sensor looks into
        b = enc(env.cloud_of(np.array([161.0, 150.0])))  # 1 px = 1 cm
        c = enc(env.cloud_of(np.array([160.0, 150.0])))
    assert torch.equal(a, c) and (a - b).abs().max() > 1e-6  # a change, not float noise: a == c


def test_cpu_preset_trains_at_a_precision_that_resolves_the_two_room_agent():
    """Under bf16 autocast a 10 px move of the agent (about 20 returns of 8,000) changed the latent
    by 37 times less than the rounding did, and a Two-Room model trained so could not see it."""
    from torchrl_pcjepa.train import precision_context

    env = make_env("tworoom")
    torch.manual_seed(0)
    jepa = PointJEPA(preset("cpu", "tworoom")).eval()
    clouds = torch.stack([env.cloud_of(np.array([160.0, 150.0])), env.cloud_of(np.array([170.0, 150.0]))])
    with torch.no_grad():
        exact = jepa.encode(clouds)
        with precision_context(jepa.cfg.train.precision):
            trained = jepa.encode(clouds).float()
    move, seen = exact[1] - exact[0], trained[1] - trained[0]
    assert (seen - move).norm() < 0.1 * move.norm()


@pytest.mark.parametrize("bad,msg", [(torch.zeros(2, 100, 2), "shape"),
                                     (torch.full((100, 3), float("nan")), "NaN"),
                                     (-torch.ones(1, 100, 3), "all-miss")])
def test_bad_clouds_are_named(bad, msg):
    enc = PointJEPA(tiny()).eval().encoder
    with pytest.raises(ValueError, match=msg):
        enc(bad)


def test_sigreg_reproduces_its_calibration():
    g = torch.Generator().manual_seed(0)
    gauss = np.mean([float(sigreg(torch.randn(128, 192, generator=g), generator=g)) for _ in range(8)])
    wide = np.mean([float(sigreg(2 * torch.randn(128, 192, generator=g), generator=g)) for _ in range(8)])
    const = float(sigreg(torch.zeros(128, 192), generator=g))
    assert gauss == pytest.approx(1.06, rel=0.1)
    assert wide == pytest.approx(31.7, rel=0.1)
    assert const > 45


def _reacher_windows(steps, gen, b=6):
    """Windows of the Reacher arm under random action blocks: the next frame follows from the actions."""
    env = make_env("reacher")
    rng = np.random.default_rng(int(torch.randint(1 << 30, (1,), generator=gen)))
    clouds, acts = [], []
    for _ in range(b):
        start, goal = env.scene.sample_task(rng)
        env.scene.reset_to(start, goal)
        blocks = rng.uniform(-1, 1, (steps, 5, 2))
        frames = []
        for blk in blocks:
            frames.append(env.cloud_of(env.scene.get_state()))
            for a in blk:
                env.scene.step(a)
        clouds.append(torch.stack(frames))
        acts.append(torch.from_numpy(blocks.reshape(steps, 10)).float())
    return TensorDict({"point_cloud": torch.stack(clouds), "action": torch.stack(acts)}, [b, steps])


@pytest.mark.heavy
@pytest.mark.parametrize("model,steps", [("point-lewm", 4), ("point-delta-jepa", 6)])
def test_a_few_hundred_steps_cut_the_prediction_loss_without_collapse(model, steps):
    torch.manual_seed(0)
    jepa = PointJEPA(tiny("reacher", model))
    gen = torch.Generator().manual_seed(0)
    batches = [_reacher_windows(steps, gen) for _ in range(4)]
    opt = torch.optim.AdamW(jepa.parameters(), lr=1e-3)
    history = []
    for i in range(200):
        out = jepa.loss(batches[i % len(batches)])
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        history.append({k: float(v) for k, v in out.items() if k != "latents"})
    first = np.mean([h["pred"] for h in history[:4]])
    last = np.mean([h["pred"] for h in history[-4:]])
    jepa.eval()
    with torch.no_grad():
        z = jepa.encode(batches[0]["point_cloud"]).reshape(-1, 32)
    assert last < first / 5, (first, last)
    assert z.std(0).min() > 1e-3 and z.std(0).mean() > 0.05  # latents still spread over the batch
    if model == "point-lewm":
        assert np.mean([h["sigreg"] for h in history[-4:]]) < 10


def test_a_card_keeps_its_ground_removal(tmp_path, clouds):
    cfg = tiny()
    cfg.encoder = dataclasses.replace(cfg.encoder, ground=(0.0, 0.0, 1.0, 0.5), min_height=0.03)
    jepa = PointJEPA(cfg).eval()
    wm = load_world_model(save_world_model(tmp_path / "m", jepa, [0.0, 0.0], [1.0, 1.0]))
    assert wm.model.cfg.encoder.ground == (0.0, 0.0, 1.0, 0.5) and wm.model.cfg.encoder.min_height == 0.03
    floor = clouds[:1].clone()
    low = (floor != -1).any(-1) & (floor[..., 2] + 0.5 < 0.03)
    assert 0 < int(low.sum()) < int((floor != -1).any(-1).sum())
    floor[low] = -1.0  # what the card's ground removal drops, dropped by hand
    with torch.no_grad():
        torch.testing.assert_close(wm.model.encode(clouds[:1]), wm.model.encode(floor), rtol=0, atol=0)


def test_checkpoint_round_trip_and_refusals(tmp_path, clouds):
    jepa = PointJEPA(tiny()).eval()
    card = save_world_model(tmp_path / "m", jepa, [0.0, 0.0], [1.0, 1.0], step=3)
    wm = load_world_model(card, env=make_env("tworoom"))
    with torch.no_grad():
        torch.testing.assert_close(wm.model.encode(clouds[:1]), jepa.encode(clouds[:1]))
    td = wm.model.encoder_module()(TensorDict({"point_cloud": clouds[:2]}, [2]))
    assert td["latent"].shape == (2, 32)
    with pytest.raises(CheckpointError, match="trained on scene 'tworoom'"):
        load_world_model(card, env=make_env("reacher"))
    weights = tmp_path / "m.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_world_model(card)
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(CheckpointError, match="not a torchrl-pcjepa-world-model"):
        load_world_model(tmp_path / "other.json")
    (tmp_path / "cut.json").write_text('{"format": "torchrl-pc')
    with pytest.raises(CheckpointError, match="truncated"):
        load_world_model(tmp_path / "cut.json")


@pytest.mark.parametrize("history", [1, 2, 3, 4])
def test_candidate_rollout_equals_the_plain_rollout(history):
    jepa = condition(PointJEPA(tiny(action_size=2)).eval(), seed=history)
    g = torch.Generator().manual_seed(0)
    z, a = torch.randn(2, history, 32, generator=g), torch.randn(2, history - 1, 10, generator=g)
    plans = torch.randn(2, 5, 6, 10, generator=g)
    with torch.no_grad():
        fast = jepa.rollout_candidates(z, a, plans)
        rep = lambda x: x.repeat_interleave(5, 0)  # noqa: E731
        plain = jepa.rollout(rep(z), rep(a), plans.reshape(10, 6, 10)).reshape(2, 5, 6, 32)
    assert (plain[:, 0] - plain[:, 1]).abs().max() > 1e-2  # the candidates' futures differ
    torch.testing.assert_close(fast, plain, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="needs"):
        jepa.rollout_candidates(z, a[:, :0] if history > 1 else torch.zeros(2, 1, 10), plans)


def test_bf16_candidate_rollout_stays_close_to_fp32():
    jepa = condition(PointJEPA(preset("cpu", "tworoom")).eval())
    g = torch.Generator().manual_seed(0)
    z, a, plans = (torch.randn(1, 3, 96, generator=g), torch.randn(1, 2, 10, generator=g),
                   torch.randn(1, 16, 5, 10, generator=g))
    with torch.no_grad():
        ref = jepa.rollout_candidates(z, a, plans)
        low = jepa.to(torch.bfloat16).rollout_candidates(z.bfloat16(), a.bfloat16(), plans.bfloat16())
    assert ((low.float() - ref).norm(dim=-1) / ref.norm(dim=-1)).max() < 0.05


@pytest.mark.parametrize("name", ["tworoom", "pusht", "reacher"])
def test_cpu_preset_tokens_reach_the_moving_entity(name):
    from torchrl_pcjepa.models.grouping import group

    env = make_env(name, seed=0, ranges=True)
    static, _ = env.sensor.static_scan()
    cfg = preset("cpu", name).encoder
    reached = []
    for _ in range(40):
        td = env.reset()
        r, cloud = td["ranges"].numpy(), td["point_cloud"]
        moving = torch.from_numpy((r >= 0) & ((static < 0) | (r < static - 1e-4)))
        assert moving.any()
        centres, _ = group(cloud, cfg.tokens, cfg.radius, cfg.group_size)
        reached.append(bool((torch.cdist(cloud[moving], centres) <= cfg.radius).any()))
    assert np.mean(reached) >= 0.7  # 64 balls reach the Two-Room agent in 40 % of these frames


def test_predictor_block_follows_the_reference():
    jepa = PointJEPA(preset("paper", "tworoom"))
    blk = jepa.predictor.blocks[0]
    assert blk.qkv.bias is None
    assert blk.attn_norm.elementwise_affine and blk.mlp[0].elementwise_affine
    assert isinstance(blk.out[-1], torch.nn.Dropout) and isinstance(blk.mlp[-1], torch.nn.Dropout)
    assert float(jepa.predictor.time.std()) == pytest.approx(1.0, rel=0.05)


@pytest.mark.parametrize("model,steps", [("point-lewm", 4), ("point-delta-jepa", 6)])
def test_a_clip_trains_as_the_windows_it_holds(model, steps):
    jepa = PointJEPA(tiny("reacher", model)).eval()
    clips = _reacher_windows(steps + 3, torch.Generator().manual_seed(1), b=2)
    # the same 8 windows laid out one by one: clip c, offset k → frames k … k + steps − 1
    windows = TensorDict({key: torch.stack([clips[key][c, k:k + steps] for c in range(2) for k in range(4)])
                          for key in ("point_cloud", "action")}, [8, steps])
    with torch.no_grad():
        torch.manual_seed(0)
        shared = jepa.loss(clips)
        torch.manual_seed(0)
        alone = jepa.loss(windows)
    for key in ("pred", "sigreg" if model == "point-lewm" else "action", "loss"):
        torch.testing.assert_close(shared[key], alone[key], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="training window has"):
        jepa.loss(clips[:, :steps - 1])


def test_delta_jepa_predicts_over_its_whole_window():
    cfg = tiny("reacher", "point-delta-jepa")
    assert (cfg.train.window, cfg.predictor.context) == (6, 5)
    jepa = PointJEPA(cfg).eval()
    z = torch.randn(2, 6, 32)
    jepa.encode = lambda clouds: z  # the loss sees these latents
    batch = TensorDict({"point_cloud": torch.zeros(2, 6, 1, 3), "action": torch.randn(2, 6, 10)}, [2, 6])
    with torch.no_grad():
        before = float(jepa.loss(batch)["pred"])
        z[:, 5] += 3.0  # the window's last frame is a prediction target
        assert float(jepa.loss(batch)["pred"]) > before + 0.1


def test_tokenizer_equals_its_plain_statement():
    """The pooled half of the second MLP's first layer is applied per group: same function."""
    tok = PointJEPA(tiny()).encoder.tokenizer
    x = torch.randn(3, 5, 8, 3)
    f = tok.first(x)
    plain = tok.second(torch.cat([f, f.amax(-2, keepdim=True).expand_as(f)], -1)).amax(-2)
    torch.testing.assert_close(tok(x), plain, atol=1e-5, rtol=1e-5)


def test_cards_that_cannot_be_honoured_are_refused(tmp_path):
    jepa = PointJEPA(tiny()).eval()
    card = save_world_model(tmp_path / "m", jepa, [0.0, 0.0], [1.0, 1.0])
    body = json.loads(card.read_text())
    assert body["architecture"] == 2 and (body["frameskip"], body["context"]) == (5, 3)

    def edited(**changes):  # sealed anew, so that the checks behind the card's hash are what refuses
        path = tmp_path / "edited.json"
        path.write_text(json.dumps(seal_card({**body, **changes})))
        return path

    with pytest.raises(CheckpointError, match="architecture 1.*retrain"):
        load_world_model(edited(architecture=1))
    with pytest.raises(CheckpointError, match="positive std"):
        load_world_model(edited(action_std=[1.0, 0.0]))
    with pytest.raises(CheckpointError, match="do not match the model's blocks"):
        load_world_model(edited(action_mean=[0.0] * 5, action_std=[1.0] * 5))
    with pytest.raises(CheckpointError, match="actions of 2 values, the cube env takes 5"):
        load_world_model(edited(scene="cube", config={**body["config"], "scene": "cube"}), env=make_env("cube"))
    with pytest.raises(CheckpointError, match="scene is 'cube', its configuration says 'tworoom'"):
        load_world_model(edited(scene="cube"))
    weights = tmp_path / "m.safetensors"
    data = bytearray(weights.read_bytes())
    data[-7] ^= 0x01  # one flipped bit inside a weight
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_world_model(card)


def test_weights_and_card_are_written_with_the_same_permissions(tmp_path):
    import os
    import stat

    card = save_world_model(tmp_path / "m", PointJEPA(tiny("tworoom")), [0.0, 0.0], [1.0, 1.0])
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    umask = os.umask(0)
    os.umask(umask)
    assert mode(card) == mode(card.with_suffix(".safetensors")) == 0o666 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]  # no temporaries left


def test_a_copied_checkpoint_keeps_its_weights_and_training_record(tmp_path):
    from torchrl_pcjepa.models import copy_world_model

    torch.manual_seed(0)
    src = save_world_model(tmp_path / "run" / "best", PointJEPA(tiny("tworoom")), [0.1, 0.0], [1.0, 2.0],
                           step=300, planning={"success": 0.75})
    dst = copy_world_model(src, tmp_path / "shipped" / "tworoom-point-lewm-cpu")
    card = json.loads(dst.read_text())
    assert card["weights"] == "tworoom-point-lewm-cpu.safetensors" and card["step"] == 300
    assert card["planning"] == {"success": 0.75} and card["action_std"] == [1.0, 2.0]
    a, b = load_world_model(src).model.state_dict(), load_world_model(dst).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
