import dataclasses

import numpy as np
import pytest
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import preset


@pytest.fixture(scope="session")
def cube_env():
    """The Cube env is slow to build (ogbench compiles the scene, our BVHs are built): share one."""
    return make_env("cube", seed=0)


@pytest.fixture(scope="module")
def reacher_ds(tmp_path_factory):
    """A small Reacher collection (4 episodes of 60 steps) that training tests share per module."""
    from torchrl_pcjepa.data.collect import collect

    return collect("reacher", 4, tmp_path_factory.mktemp("d") / "reacher", workers=2, max_steps=60,
                   progress=False)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def tiny_config(scene="tworoom", model="point-lewm", action_size=2):
    """A world model small enough to train for a few hundred steps inside a test."""
    cfg = preset("cpu", scene, model, action_size)
    cfg.encoder = dataclasses.replace(cfg.encoder, tokens=32, group_size=8, tokenizer_hidden=(32, 64),
                                      width=32, depth=1, heads=2, mlp=64, latent=32)
    cfg.predictor = dataclasses.replace(cfg.predictor, width=32, depth=1, heads=2, head_dim=16, mlp=64,
                                        action_hidden=32, projector_hidden=64, dropout=0.0)
    cfg.objective = dataclasses.replace(cfg.objective, decoder_depth=1, decoder_heads=2,
                                        decoder_head_dim=16, decoder_ffn=64, sigreg_projections=64)
    return cfg


def condition(jepa, seed=0, scale=0.5):
    """Random AdaLN conditioning: an untrained predictor is the identity on its input (zero-init
    gates), so actions would not change its predictions and every plan would cost the same."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for blk in jepa.predictor.blocks:
            for p in blk.ada.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * scale)
    return jepa
