import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from torchrl_pcjepa import RangeNoise, ReturnDropout, make_env
from torchrl_pcjepa.transforms import valid_mask


def _cloud(n=4000, misses=500):
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 1.0, 0.5]) + torch.tensor([1.0, -0.5, -0.2])
    pts[:misses] = -1.0
    return pts


def test_noise_moves_returns_along_their_rays_with_the_relative_sigma():
    cloud = _cloud()
    out = RangeNoise(0.01, seed=0).perturb(cloud)
    valid = valid_mask(cloud)
    assert torch.equal(out[~valid], cloud[~valid])
    cross = torch.linalg.cross(out[valid], cloud[valid]).norm(dim=-1)
    assert cross.max() < 1e-5  # same line of sight
    p = cloud[valid]
    diag = (p.max(0).values - p.min(0).values).norm()
    dr = out[valid].norm(dim=-1) - p.norm(dim=-1)
    assert dr.std().item() == pytest.approx(0.01 * diag.item(), rel=0.1)
    assert abs(dr.mean().item()) < 0.1 * 0.01 * diag.item()


def test_noise_is_seeded_and_batches():
    cloud = torch.stack([_cloud(), _cloud() * 2])
    a = RangeNoise(0.005, seed=3).perturb(cloud)
    b = RangeNoise(0.005, seed=3).perturb(cloud)
    c = RangeNoise(0.005, seed=4).perturb(cloud)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == cloud.shape


def test_dropout_removes_the_exact_fraction_of_returns():
    cloud = _cloud()
    out = ReturnDropout(0.25, seed=0).perturb(cloud)
    before, after = valid_mask(cloud), valid_mask(out)
    assert int(before.sum() - after.sum()) == round(0.25 * int(before.sum()))
    assert torch.equal(out[after], cloud[after])  # survivors untouched
    assert (out[~after] == -1).all()


def test_all_miss_frames_pass_through():
    cloud = -torch.ones(100, 3)
    assert torch.equal(RangeNoise(0.005).perturb(cloud), cloud)
    assert torch.equal(ReturnDropout(0.5).perturb(cloud), cloud)


def test_bad_fractions_and_shapes_are_refused():
    with pytest.raises(ValueError, match="fraction"):
        RangeNoise(-0.1)
    with pytest.raises(ValueError, match="fraction"):
        ReturnDropout(1.5)
    with pytest.raises(ValueError, match=r"\(..., N, 3\)"):
        RangeNoise(0.01)._apply_transform(torch.zeros(10, 2))


def test_goal_cloud_is_degraded_once_per_episode_and_held():
    env = TransformedEnv(make_env("tworoom", seed=0), Compose(
        ReturnDropout(0.5, in_keys=["point_cloud", "goal_point_cloud"], seed=1)))
    td = env.reset()
    base = env.base_env
    clean_goal = base.cloud_of(base.scene.goal_state)
    assert valid_mask(td["goal_point_cloud"]).sum() < 0.6 * valid_mask(clean_goal).sum()
    roll = env.rollout(4, auto_reset=False, tensordict=td)
    goals = roll["next", "goal_point_cloud"]
    assert all(torch.equal(g, td["goal_point_cloud"]) for g in goals)
    obs = roll["next", "point_cloud"]
    clean = base.cloud_of(base.scene.get_state())
    assert valid_mask(obs[-1]).sum() < 0.6 * valid_mask(clean).sum()
    td2 = env.reset()
    assert not torch.equal(td2["goal_point_cloud"], td["goal_point_cloud"])
