"""Run by tests/test_train.py under torchrun: two gloo processes train one tiny model."""

import sys

import torch
import torch.distributed as dist

from conftest import tiny_config
from torchrl_pcjepa.train import train

data, out = sys.argv[1], sys.argv[2]
cfg = tiny_config("reacher")
cfg.train.epochs, cfg.train.steps_per_epoch, cfg.train.batch_size = 1, 4, 4
train(cfg, data, out, progress=False, monitor_pairs=0)
# DDP keeps the replicas identical: every rank must end with the same weights.
flat = torch.cat([p.detach().flatten() for p in torch.load(f"{out}/trainer.pt", weights_only=True)["model"].values()
                  if p.dtype.is_floating_point])
gathered = [torch.zeros_like(flat) for _ in range(dist.get_world_size())]
dist.all_gather(gathered, flat)
assert all(torch.equal(g, gathered[0]) for g in gathered)
print(f"rank {dist.get_rank()} ok")
dist.destroy_process_group()
