"""The ``pcjepa`` console script: one entry point, one small function per command."""

from __future__ import annotations

import argparse
import sys


def _cmd_render(args) -> None:
    import numpy as np

    from torchrl_pcjepa.env import make_env
    from torchrl_pcjepa.render import save_scan_png

    panels = []
    for name in args.envs:
        env = make_env(name, seed=args.seed)
        env.reset()
        rng = np.random.default_rng(args.seed)
        for _ in range(args.steps):
            env.scene.step(rng.uniform(-1, 1, env.scene.action_dim))
        state = env.scene.get_state()
        hit = env.sensor.cast(env.scene.pose(state))
        ground = np.isin(hit.geom, env.scene.ground_geoms)
        panels.append((name, env.scene.render(state), env.sensor.to_points(hit.dist), env.sensor,
                       ground))
    save_scan_png(args.out, panels)
    print(f"wrote {args.out}")


def _cmd_stats(args) -> None:
    from torchrl_pcjepa.env import ENV_NAMES, make_env
    from torchrl_pcjepa.scanstats import format_table, scene_scan_stats

    names = ENV_NAMES if args.target == "all" else [args.target]
    if args.target not in ENV_NAMES and args.target != "all":
        raise SystemExit(f"pcjepa stats: {args.target!r} is not a scene ({', '.join(ENV_NAMES)}) "
                         "or 'all'")
    rows = []
    for name in names:
        env = make_env(name)
        rows.append(scene_scan_stats(env.scene, env.sensor, frames=args.frames, seed=args.seed))
    print(format_table(rows))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``pcjepa`` (exposed for tests and documentation)."""
    p = argparse.ArgumentParser(prog="pcjepa", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="draw scans of scenes beside their simulator view (PNG)")
    r.add_argument("envs", nargs="+", help="scene names (tworoom, pusht, reacher, cube)")
    r.add_argument("--out", default="scan.png")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--steps", type=int, default=10, help="random steps before the scan")
    r.set_defaults(func=_cmd_render)

    s = sub.add_parser("stats", help="ground share, moving returns and misses per frame")
    s.add_argument("target", help="a scene name or 'all'")
    s.add_argument("--frames", type=int, default=300)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=_cmd_stats)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, KeyError, FileNotFoundError) as err:
        print(f"pcjepa {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
