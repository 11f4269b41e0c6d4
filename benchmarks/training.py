"""Windows per second of a CPU-preset training step: the earlier step against today's, in one run.

    python benchmarks/training.py [--scene tworoom] [--batch 32] [--clip 8] [--repeats 5]

The earlier step is the tokenizer as first written (``amax`` pooling, the second MLP applied to
``[f, max f]`` at every point) on independent windows; today's pools with ``max(...).values`` and
applies the pooled half of that linear map once per group (the same function). Today's step runs
on independent windows and on the same number of windows cut from clips (``--windows-per-clip``:
``batch / clip`` clips of ``window + clip − 1`` model steps, each frame encoded once). All run in
fp32, the CPU preset's precision; a row runs today's step under bfloat16 autocast, which is
faster on CPUs with AMX-BF16 but cannot resolve Two-Room's agent (see ``cpu_preset``), and a last
one the predictor stage's step (``--frozen-encoder``) on the same windows' cached latents. The steps
are timed alternately, so a machine shared with other jobs slows them alike; the table also splits
today's step on independent windows into its parts.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
import numpy as np
import torch

from timing import median_seconds
from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import PointJEPA, preset
from torchrl_pcjepa.models import encoder as encoder_module
from torchrl_pcjepa.models.grouping import group
from torchrl_pcjepa.models.objectives import sigreg
from torchrl_pcjepa.train import precision_context


def _earlier_tokenizer(self, offsets):
    f = self.first(offsets)
    g = f.amax(-2, keepdim=True).expand_as(f)
    return self.second(torch.cat([f, g], -1)).amax(-2)


def _windows(scene: str, batch: int, steps: int, seed: int = 0) -> dict:
    """``batch`` windows of ``steps`` scans 5 random actions apart, and z-scored-sized action blocks."""
    env = make_env(scene, seed=seed)
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(batch):
        td = env.reset()
        frames = [td["point_cloud"]]
        for _ in range(steps - 1):
            for _ in range(5):
                td = env.step(td.set("action", torch.as_tensor(
                    rng.uniform(-1, 1, env.scene.action_dim), dtype=torch.float32)))["next"]
            frames.append(td["point_cloud"])
        clouds.append(torch.stack(frames))
    return {"point_cloud": torch.stack(clouds),
            "action": torch.randn(batch, steps, 5 * env.scene.action_dim)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="tworoom")
    ap.add_argument("--batch", type=int, default=32, help="windows per step (the CPU preset's batch)")
    ap.add_argument("--clip", type=int, default=8, help="windows per clip of the clip rows")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if args.batch % args.clip:
        ap.error(f"--batch {args.batch} must be a multiple of --clip {args.clip}")
    cfg = preset("cpu", args.scene)
    batch = _windows(args.scene, args.batch, cfg.train.window)
    clips = _windows(args.scene, args.batch // args.clip, cfg.train.window + args.clip - 1, seed=1)
    load = os.getloadavg()[0]

    frozen_cfg = copy.deepcopy(cfg)
    frozen_cfg.train.frozen_encoder = True
    with torch.no_grad():
        cached = {"latent": PointJEPA(cfg).eval().encode(batch["point_cloud"]), "action": batch["action"]}

    def step_fn(earlier: bool, precision: str = "fp32", batch=batch, cfg=cfg):
        torch.manual_seed(0)
        model = PointJEPA(cfg).train()
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.train.lr)
        autocast = precision_context(precision)

        def step():
            saved = encoder_module.Tokenizer.forward
            if earlier:
                encoder_module.Tokenizer.forward = _earlier_tokenizer
            try:
                with autocast:
                    losses = model.loss(batch)
                opt.zero_grad(set_to_none=True)
                losses["loss"].backward()
                opt.step()
            finally:
                encoder_module.Tokenizer.forward = saved
            return losses["loss"].item()

        return step

    clip_row = f"today, {args.batch // args.clip} clips of {args.clip} windows (fp32)"
    frozen_row = "predictor stage: frozen encoder, cached latents (fp32)"
    steps = {"earlier (fp32)": step_fn(True), "today (fp32)": step_fn(False),
             clip_row: step_fn(False, batch=clips), "today, bf16 autocast": step_fn(False, "bf16"),
             frozen_row: step_fn(False, batch=cached, cfg=frozen_cfg)}
    for fn in steps.values():
        fn()  # numba and allocator warm-up
    times: dict = {k: [] for k in steps}
    for _ in range(args.repeats):  # alternate, so that contention hits both
        for k, fn in steps.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}

    # where today's step goes
    model = PointJEPA(cfg).train()
    clouds = batch["point_cloud"].reshape(-1, *batch["point_cloud"].shape[-2:])
    e = cfg.encoder
    def encoder_fb():
        model.projector(model.encoder(clouds)).sum().backward()

    z = torch.randn(args.batch, cfg.train.window, e.latent, requires_grad=True)

    def predictor_fb():
        model.predict(z[:, :model.context], batch["action"][:, :model.context]).sum().backward()

    def sigreg_fb():
        sigreg(z.transpose(0, 1), cfg.objective.sigreg_projections, cfg.objective.sigreg_knots).backward()

    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    parts = {
        "grouping (FPS + ball query)": lambda: group(clouds, e.tokens, e.radius, e.group_size, 1),
        "encoder + projector fwd+bwd (incl. grouping)": encoder_fb,
        "predictor fwd+bwd": predictor_fb,
        "SIGReg fwd+bwd": sigreg_fb,
        "AdamW step": opt.step,
    }
    windows = args.batch
    print(f"scene {args.scene}, CPU preset, {windows} windows × {cfg.train.window} frames per step, "
          f"{torch.get_num_threads()} threads, load average {load:.2f} at start\n")
    print("| step | clouds encoded | s/step (median) | windows/s | ratio |")
    print("|---|---|---|---|---|")
    for k in steps:
        n = {clip_row: clips["point_cloud"].shape[:2].numel(), frozen_row: 0}.get(
            k, batch["point_cloud"].shape[:2].numel())
        print(f"| {k} | {n} | {med[k]:.3f} | {windows / med[k]:.1f} | {med['earlier (fp32)'] / med[k]:.2f}x |")
    print("\n| part of today's fp32 step | s (median) |")
    print("|---|---|")
    for name, fn in parts.items():
        print(f"| {name} | {median_seconds(fn, args.repeats):.3f} |")


if __name__ == "__main__":
    main()
