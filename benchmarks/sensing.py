"""Sensing speed: our scan against one plain ``mujoco.mj_multiRay`` over the same rays, same run.

Prints per scene the median ms per frame and rays per second of both, the speed ratio, and the share
of rays whose range agrees within 1 mm; then env steps per second of ``make_env("cube")``.

    python benchmarks/sensing.py [--frames 50]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from timing import median_seconds
from torchrl_pcjepa import ENV_NAMES, make_env


def bench_scene(name: str, frames: int, seed: int = 0) -> dict:
    env = make_env(name, seed=seed)
    scene, sensor = env.scene, env.sensor
    rng = np.random.default_rng(seed)
    ours, plain, agree = [], [], []
    start, goal = scene.sample_task(rng)
    scene.reset_to(start, goal)
    sensor.cast(scene.pose(scene.get_state()))  # compile and warm caches outside the timing
    for _ in range(frames):
        for _ in range(3):
            scene.step(rng.uniform(-1, 1, scene.action_dim))
        data = scene.pose(scene.get_state())
        ours.append(1e3 * median_seconds(lambda: sensor.cast(data), 5))
        plain.append(1e3 * median_seconds(lambda: sensor.cast_plain(data), 5))
        a, b = sensor.cast(data).dist, sensor.cast_plain(data).dist
        agree.append(np.mean(np.abs(a - b) <= 1e-3))
    o, p = float(np.median(ours)), float(np.median(plain))
    return {"scene": name, "ours_ms": o, "plain_ms": p, "ratio": p / o,
            "ours_rays_s": sensor.num_rays / o * 1e3, "plain_rays_s": sensor.num_rays / p * 1e3,
            "agree": float(np.min(agree))}


def bench_env_steps(name: str, steps: int) -> float:
    env = make_env(name, seed=0)
    env.reset()
    env.rollout(5, break_when_any_done=False)
    t = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| scene | ours ms/frame | plain mj_multiRay ms/frame | ratio | ours rays/s | plain rays/s "
          "| min share within 1 mm |")
    print("|---|---|---|---|---|---|---|")
    for name in ENV_NAMES:
        r = bench_scene(name, args.frames)
        print(f"| {r['scene']} | {r['ours_ms']:.2f} | {r['plain_ms']:.2f} | {r['ratio']:.1f}x "
              f"| {r['ours_rays_s']:.2e} | {r['plain_rays_s']:.2e} | {100 * r['agree']:.2f} % |")
    print(f"\nmake_env('cube') with the sensor on: {bench_env_steps('cube', args.steps):.0f} steps/s")


if __name__ == "__main__":
    main()
