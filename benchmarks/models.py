"""Encoder and training-step speed of both presets on CPU, grouping against its reference, sizes.

    python benchmarks/models.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import resource

import torch
from tensordict import TensorDict

from timing import median_seconds
from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import PointJEPA, preset
from torchrl_pcjepa.models.grouping import (ball_query, farthest_point_sample, pack_valid, reference_ball_query,
                                            reference_fps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    env = make_env("pusht", seed=0)
    clouds = torch.stack([env.reset()["point_cloud"] for _ in range(args.batch)])
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    print("| preset | encoder params | predictor params | encoder fwd clouds/s | fwd+bwd clouds/s "
          "| train step s (batch) | process peak RSS MB |")
    print("|---|---|---|---|---|---|---|")
    for name in ("cpu", "paper"):
        jepa = PointJEPA(preset(name, "pusht"))
        with torch.no_grad():
            jepa.eval()
            fwd = median_seconds(lambda: jepa.encode(clouds), args.repeats)
        jepa.train()
        fb = median_seconds(lambda: jepa.encoder(clouds).sum().backward(), args.repeats)
        t = jepa.cfg.train.window
        b = max(1, args.batch // t)
        batch = TensorDict({"point_cloud": clouds[: b * t].reshape(b, t, -1, 3),
                            "action": torch.randn(b, t, jepa.cfg.predictor.action_dim)}, [b, t])
        opt = torch.optim.AdamW(jepa.parameters())

        def step():
            opt.zero_grad()
            jepa(batch)["loss"].backward()
            opt.step()

        step()
        st = median_seconds(step, args.repeats)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the process so far
        print(f"| {name} | {count(jepa.encoder) / 1e6:.2f} M | {count(jepa.predictor) / 1e6:.2f} M "
              f"| {args.batch / fwd:.0f} | {args.batch / fb:.0f} | {st:.2f} ({b}×{t} clouds) | {peak:.0f} |")
    points, lengths = pack_valid(clouds)
    g = preset("paper", "pusht").encoder
    fast = median_seconds(lambda: ball_query(points, lengths, farthest_point_sample(points, lengths, g.tokens),
                                      g.radius, g.group_size), args.repeats)
    ref = median_seconds(lambda: reference_ball_query(points, lengths, reference_fps(points, lengths, g.tokens),
                                               g.radius, g.group_size), 1)
    print(f"\nFPS {g.tokens} + ball query, {args.batch} Push-T clouds: ours {1e3 * fast / args.batch:.2f} ms "
          f"per cloud, straightforward reference {1e3 * ref / args.batch:.2f} ms per cloud, "
          f"{ref / fast:.1f}x")


if __name__ == "__main__":
    main()
