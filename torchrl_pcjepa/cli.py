"""The ``pcjepa`` console script: one entry point, one small function per command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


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
    from pathlib import Path

    from torchrl_pcjepa.env import ENV_NAMES, make_env
    from torchrl_pcjepa.scanstats import format_table, scene_scan_stats

    if args.target not in ENV_NAMES and args.target != "all":
        if not Path(args.target).exists():
            raise ValueError(f"{args.target!r} is neither a scene ({', '.join(ENV_NAMES)}, all) nor "
                             "a dataset folder")
        from torchrl_pcjepa.data.dataset import open_dataset
        from torchrl_pcjepa.scanstats import dataset_scan_stats, format_dataset_table

        print(format_dataset_table(*dataset_scan_stats(open_dataset(args.target), args.frames)))
        return
    names = ENV_NAMES if args.target == "all" else [args.target]
    rows = []
    for name in names:
        env = make_env(name)
        rows.append(scene_scan_stats(env.scene, env.sensor, frames=args.frames, seed=args.seed))
    print(format_table(rows))


def _cmd_collect(args) -> None:
    from torchrl_pcjepa.data.collect import collect

    ds = collect(args.env, args.episodes, args.out, seed=args.seed, workers=args.workers,
                 max_steps=args.max_steps, policy_kwargs=dict(args.policy))
    reached = [ok for _, _, ok in ds.meta.episodes]
    print(f"wrote {len(ds)} frames in {len(reached)} episodes to {args.out}; "
          f"{100 * sum(reached) / len(reached):.0f} % reached their goal; "
          f"{_bytes_per_frame(ds):,.0f} bytes per frame")


def _cmd_resense(args) -> None:
    from torchrl_pcjepa.data.resense import resense

    ds = resense(args.input, args.env, args.out, workers=args.workers)
    print(f"re-sensed {len(ds)} frames of {len(ds.meta.episodes)} episodes into {args.out}")


def _cmd_train(args) -> None:
    from torchrl_pcjepa.data.dataset import open_dataset
    from torchrl_pcjepa.models.config import preset
    from torchrl_pcjepa.models.token_wm import TOKEN_KINDS, token_preset
    from torchrl_pcjepa.train import train

    _register_backbone(args)
    ds = open_dataset(args.data)
    meta = ds.meta
    if args.model in TOKEN_KINDS:
        for flag, name in (("--fps-start", "fps_start"), ("--windows-per-clip", "windows_per_clip"),
                           ("--frozen-encoder", "frozen_encoder"), ("--tokens", "tokens"),
                           ("--rollout-steps", "rollout_steps"), ("--predictor-depth", "predictor_depth"),
                           ("--encoder-from", "encoder_from"), ("--min-height", "min_height"),
                           ("--sigreg-weight", "sigreg_weight"), ("--sigreg-projections", "sigreg_projections"),
                           ("--sigreg-frames", "sigreg_frames"), ("--encoder-lr-scale", "encoder_lr_scale")):
            if getattr(args, name) is not None:
                raise SystemExit(f"{flag} applies to the point models; token models train on cached grids")
        cfg = token_preset(args.preset, meta.scene, args.model, meta.action_dim, args.backbone,
                           args.backbone_features)
    elif args.backbone is not None:
        raise SystemExit("--backbone applies to --model frozen-wm")
    else:
        cfg = preset(args.preset, meta.scene, args.model, action_size=meta.action_dim)
        if args.tokens is not None:
            cfg.encoder = dataclasses.replace(cfg.encoder, tokens=args.tokens)
        if args.predictor_depth is not None:
            cfg.predictor = dataclasses.replace(cfg.predictor, depth=args.predictor_depth)
        if args.min_height is not None:
            if not args.min_height >= 0:
                raise SystemExit(f"--min-height must be a height in metres >= 0, got {args.min_height}")
            cfg.encoder = dataclasses.replace(cfg.encoder, ground=ds.ground_plane(),
                                              min_height=args.min_height)
    for name in ("sigreg_weight", "sigreg_projections"):
        if getattr(args, name) is not None:
            if cfg.objective.kind != "sigreg":
                raise SystemExit(f"--{name.replace('_', '-')} sets Point-LeWM's SIGReg term; "
                                 f"{args.model} has no SIGReg")
            setattr(cfg.objective, name, getattr(args, name))
    if args.sigreg_frames is not None:
        if cfg.objective.kind != "sigreg":
            raise SystemExit(f"--sigreg-frames feeds Point-LeWM's SIGReg term; {args.model} has no SIGReg")
        cfg.train.sigreg_frames = args.sigreg_frames
    for name in ("epochs", "schedule_epochs", "batch_size", "lr", "steps_per_epoch", "seed", "precision",
                 "fps_start", "windows_per_clip", "frozen_encoder", "rollout_steps", "encoder_lr_scale"):
        if getattr(args, name) is not None:
            setattr(cfg.train, name, getattr(args, name))
    row = train(cfg, args.data, args.out, resume=args.resume, device=args.device,
                max_steps=args.max_steps, init_from=args.init_from, monitor_pairs=args.monitor_pairs,
                monitor_episodes=args.monitor_episodes, token_cache=args.token_cache,
                encoder_from=args.encoder_from, monitor_probe=args.monitor_probe, trust=args.trust_card)
    print(train_summary(row, Path(args.out), args.monitor_episodes))


def train_summary(row: dict, out: Path, monitor_episodes: int) -> str:
    """The line a finished training run prints: its last signals and where its models are, with the
    rule that chose ``best.json`` (no simulated episodes: the open-loop error alone)."""
    shown = ("val_pred", "open_loop_error", "action_spread", "success")
    signals = ", ".join(f"{k} {row[k]:.3g}" for k in shown if k in row)
    rule = ("simulated planning success, then open-loop error" if monitor_episodes
            else "open-loop error on the validation pairs")
    return (f"trained to step {row.get('step', '?')}" + (f" ({signals})" if signals else "") +
            f"; last model {out / 'model.json'}" +
            (f", best by {rule} {out / 'best.json'}" if (out / "best.json").exists() else "") +
            f"; per-epoch log {out / 'log.jsonl'}")


def _cmd_train_goal(args) -> None:
    from torchrl_pcjepa.models.target import target_preset
    from torchrl_pcjepa.train_goal import train_goal

    cfg = target_preset(args.preset, args.head, args.use_z)
    for name in ("epochs", "batch_size", "seed"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    _register_backbone(args)
    best = train_goal(args.ckpt, args.data, args.out, cfg, episodes=args.episodes, resume=args.resume,
                      cache=args.cache, trust=args.trust_card)
    out = Path(args.out)
    print(f"{args.head} head{' with z_t' if args.use_z else ''}: best epoch {best['epoch']} (validation "
          f"mse {best['val_mse']:.3f}, goal closer than the current latent on {100 * best['val_closer']:.0f} % "
          f"of pairs); head {out / 'head.json'}; per-epoch log {out / 'log.jsonl'}")


def _cmd_eval(args) -> None:
    from torchrl_pcjepa.evaluate import EvalConfig, evaluate, parse_seeds
    from torchrl_pcjepa.paths import recorded_path

    cfg = EvalConfig(seeds=parse_seeds(args.seeds), episodes=args.episodes, planner=args.planner,
                     policy=args.policy, budget=args.budget, noise=args.noise, dropout=args.dropout,
                     scope=args.scope, goal=args.goal,
                     goal_ckpt=None if args.goal_ckpt is None else recorded_path(args.goal_ckpt))
    if cfg.policy == "mpc" and args.ckpt is None:
        raise ValueError("--policy mpc needs --ckpt (a model.json); --policy random needs none")
    args.out = args.out or _eval_out(args)
    backbone = _register_backbone(args)
    s = evaluate(args.data, cfg, ckpt=args.ckpt, out=args.out, workers=args.workers, trust=args.trust_card,
                 backbone=None if backbone is None or args.workers == 1 else backbone, batch=args.batch)
    solve = f", mean solve {s['solve_seconds_mean']:.2f} s" if s["solve_seconds_mean"] else ""
    print(f"{s['scene']} {args.policy if args.policy == 'random' else args.planner}: success "
          f"{s['mean']:.1f} ± {s['sd']:.1f} % over {len(cfg.seeds)} seeds × {args.episodes} episodes{solve} "
          f"({s['solved_at_start_percent']:.1f} % of the pairs start solved); results in {args.out}")


def _cmd_degrade(args) -> None:
    from torchrl_pcjepa.analysis.degrade import CONDITIONS, degrade, select_conditions
    from torchrl_pcjepa.evaluate import EvalConfig, parse_seeds

    cfg = EvalConfig(seeds=parse_seeds(args.seeds), episodes=args.episodes, planner=args.planner)
    conditions = select_conditions(args.conditions.split(",")) if args.conditions else CONDITIONS
    degrade(args.ckpt, args.data, args.out, cfg, workers=args.workers, trust=args.trust_card, batch=args.batch,
            conditions=conditions)
    print((Path(args.out) / "degrade.md").read_text(), end="")
    print(f"wrote degrade.md, degrade.csv and degrade.png to {args.out} (one eval folder per condition)")


def _cmd_probe(args) -> None:
    from torchrl_pcjepa.analysis.probe import format_probe_table, probe

    _register_backbone(args)
    s = probe(args.ckpt, args.data, args.out, every=args.every, seed=args.seed,
              batch_size=args.batch_size, device=args.device, epochs=args.mlp_epochs, trust=args.trust_card)
    print(format_probe_table(s))
    print(f"wrote probe.md, probe.csv and probe.png to {args.out} (latents cached in {args.out}/latents)")


def _cmd_attention(args) -> None:
    from torchrl_pcjepa.analysis.attention import attention_figure

    s = attention_figure(args.ckpt, args.out, env=args.env, seed=args.seed, trust=args.trust_card,
                         starts=args.starts)
    over = f" (means over {s['starts']} start states)" if s["starts"] > 1 else ""
    wrote = f"{args.out} and {Path(args.out).with_suffix('.json')}" if s["starts"] > 1 else args.out
    print(f"{s['scene']}: {100 * s['moving_attention']:.1f} % of the CLS attention lies on the moving "
          f"entities ({100 * s['moving_returns']:.1f} % of the returns; the tokens' balls hold "
          f"{100 * s['covered_returns']:.0f} % of the returns){over}; wrote {wrote}")


def _cmd_compare(args) -> None:
    from torchrl_pcjepa.analysis.stats import (check_same_lists, format_comparison, load_eval,
                                               paired_comparison, paired_rates, save_comparison_png)

    if all((Path(x) / "clean").is_dir() for x in (args.a, args.b)):
        from torchrl_pcjepa.analysis.degrade import compare_sweeps

        print(compare_sweeps(args.a, args.b, margin=args.margin))
        return
    a, b = load_eval(args.a), load_eval(args.b)
    check_same_lists(a, b)
    if None in (a["data"], b["data"]):
        print("pcjepa compare: warning: an output does not record its dataset, so only its seeds, "
              "episodes and scene were checked", file=sys.stderr)
    if a["config"].get("budget") != b["config"].get("budget"):
        print(f"pcjepa compare: note: the budgets differ ({a['config'].get('budget')} vs "
              f"{b['config'].get('budget')} env steps)", file=sys.stderr)
    r = paired_comparison(*paired_rates(a, b), margin=args.margin)
    print(format_comparison(a, b, r))
    if args.plot:
        save_comparison_png(a, b, r, args.plot)
        print(f"wrote {args.plot}")


def _register_backbone(args):
    """The frozen backbone the user named with ``--backbone module:factory``, imported and registered
    under that name (a frozen-wm card naming it then finds it); None without the flag. Only a name
    typed on the command line is ever imported, never one read from a card."""
    spec = getattr(args, "backbone", None)
    if spec is None:
        return None
    from torchrl_pcjepa.models.token_wm import load_backbone, register_backbone

    net = load_backbone(spec)
    register_backbone(spec, lambda: net)
    return net


def _bytes_per_frame(ds) -> float:
    from pathlib import Path

    size = sum(p.stat().st_size for p in Path(ds.folder, "frames").glob("**/*.memmap"))
    return size / ds.meta.capacity


def _at_least(low: int):
    """An argparse type: a whole number of at least ``low``, refused before anything runs."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if n < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {n}")
        return n
    return parse


COUNT, NATURAL = _at_least(1), _at_least(0)


def _policy_arg(text: str) -> tuple:
    """An argparse type: ``KEY=VALUE`` with VALUE read as JSON (a number, true, null) or else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, e.g. noise_max=0.6, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _eval_out(args) -> str:
    """A default output folder per model, planner, policy and degradation, so that runs do not collide."""
    if args.policy == "random":
        from torchrl_pcjepa.data.dataset import open_dataset

        name = f"{open_dataset(args.data).scene}-random"
    else:
        ckpt = Path(args.ckpt)
        name = f"{ckpt.parent.name}-{ckpt.stem}" if ckpt.stem in ("model", "best") else ckpt.stem
        name += "" if args.planner == "ours" else f"-{args.planner}"
        if args.goal == "target":
            name += f"-target-{Path(args.goal_ckpt).parent.name}"
    degraded = [f"noise{args.noise:g}"] * bool(args.noise) + [f"dropout{args.dropout:g}"] * bool(args.dropout)
    if degraded:
        name += "-" + "-".join(degraded) + ("-both" if args.scope == "both" else "")
    return str(Path("eval") / name)


class _ShowDefaults(argparse.ArgumentDefaultsHelpFormatter):
    """Help lines end with their default, except where there is none to show (required options,
    switches, and options whose help says what None means)."""

    def _get_help_string(self, action):
        if action.required or action.default in (None, False) or action.help is None:
            return action.help
        return super()._get_help_string(action)


def _trust_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trust-card", dest="trust_card", action="store_true",
                   help="load model and head cards whose card_sha256 is missing or does not match (cards you "
                   "edited, or written before cards were sealed); their fields are still checked against "
                   "the weights")


def _batch_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=COUNT, default=1,
                   help="episodes each process plays in lockstep, their CEM solves in one planner call "
                   "(our planner only; each episode keeps its own seeded draws, docs/planning.md)")


def _backbone_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbone", default=None,
                   help="frozen-wm cards: 'module:factory' returning the frozen per-point network the card "
                   "names (the same name); imported because you typed it, never because a card says so")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``pcjepa`` (exposed for tests and documentation)."""
    p = argparse.ArgumentParser(
        prog="pcjepa", description="JEPA world models that plan from point-cloud scans: scenes, datasets, "
        "training, latent-MPC evaluation and analysis. `pcjepa COMMAND --help` lists a command's options.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, **kwargs) -> argparse.ArgumentParser:
        return sub.add_parser(name, formatter_class=_ShowDefaults, **kwargs)

    r = command("render", help="draw scans of scenes beside their simulator view (PNG)")
    r.add_argument("envs", nargs="+", help="scene names (tworoom, pusht, reacher, cube)")
    r.add_argument("--out", default="scan.png", help="PNG to write")
    r.add_argument("--seed", type=NATURAL, default=0, help="env seed")
    r.add_argument("--steps", type=NATURAL, default=10, help="random steps before the scan")
    r.set_defaults(func=_cmd_render)

    s = command("stats", help="ground share, moving returns and misses per frame")
    s.add_argument("target", help="a scene name, 'all', or a dataset folder")
    s.add_argument("--frames", type=COUNT, default=300, help="frames to scan (up to, for a dataset)")
    s.add_argument("--seed", type=NATURAL, default=0, help="seed of the random frames")
    s.set_defaults(func=_cmd_stats)

    c = command("collect", help="record episodes of a scene's data policy into a dataset folder")
    c.add_argument("env", help="scene: tworoom, pusht, reacher or cube")
    c.add_argument("--episodes", type=COUNT, required=True, help="episodes to record (a rerun adds the missing ones)")
    c.add_argument("--out", required=True, help="dataset folder")
    c.add_argument("--seed", type=NATURAL, default=0, help="episode i is seeded by seed and i")
    c.add_argument("--workers", type=COUNT, default=2, help="processes (MuJoCo ray casting holds the GIL)")
    c.add_argument("--max-steps", type=COUNT, default=None, help="episode cap (None: the scene's)")
    c.add_argument("--policy", type=_policy_arg, action="append", default=[], metavar="KEY=VALUE",
                   help="an argument of the scene's data policy (repeatable), e.g. noise_max=0.6 "
                        "for Push-T episodes whose noise std is drawn in [0.1, 0.6]")
    c.set_defaults(func=_cmd_collect)

    rs = command("resense", help="cast the sensor on every recorded state of a dataset or HDF5 file")
    rs.add_argument("input", help="a dataset folder or a stable-worldmodel HDF5 file")
    rs.add_argument("--env", required=True, help="scene whose sensor re-casts the scans")
    rs.add_argument("--out", required=True, help="dataset folder to write")
    rs.add_argument("--workers", type=COUNT, default=2, help="processes")
    rs.set_defaults(func=_cmd_resense)

    t = command("train", help="train a world model on a dataset folder (under torchrun for several processes)")
    t.add_argument("--model", choices=["point-lewm", "point-delta-jepa", "vox-wm", "frozen-wm"], required=True,
                   help="point encoder with the SIGReg (LeWM) or action-reconstruction (Delta-JEPA) objective, "
                   "or a token predictor over frozen voxel statistics (Vox-WM) or a frozen backbone's features")
    t.add_argument("--backbone", default=None,
                   help="frozen-wm: 'module:factory' returning the frozen per-point network (coordinates → features); "
                   "imported because you typed it: a card only names its backbone")
    t.add_argument("--backbone-features", dest="backbone_features", type=NATURAL, default=0,
                   help="frozen-wm: the backbone's feature width (Utonia: 576)")
    t.add_argument("--token-cache", dest="token_cache", default=None,
                   help="token models: folder caching every frame's grid (default: OUT/tokens)")
    t.add_argument("--data", required=True, help="dataset folder (pcjepa collect or resense)")
    t.add_argument("--out", required=True, help="run folder: model.json/.safetensors, trainer.pt, log")
    t.add_argument("--preset", choices=["cpu", "paper"], default="cpu",
                   help="model and training sizes: the paper's, or a small one that trains on CPUs")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--device", default=None, help="torch device (None: cuda when available, else cpu)")
    t.add_argument("--init-from", dest="init_from", default=None,
                   help="model.json to start from (fresh optimiser and schedule)")
    t.add_argument("--encoder-from", dest="encoder_from", default=None,
                   help="point models: model.json of a point model of any objective whose encoder and "
                   "projector this run starts from (the rest fresh; the encoders must be configured alike)")
    t.add_argument("--epochs", type=COUNT, help="epochs to run (None: the preset's)")
    t.add_argument("--schedule-epochs", dest="schedule_epochs", type=COUNT,
                   help="length of the cosine schedule in epochs (default: --epochs)")
    t.add_argument("--precision", choices=["bf16", "fp32"],
                   help="autocast of the training step (None: the preset's; CPUs without bf16 units are slower in bf16)")
    t.add_argument("--monitor-pairs", dest="monitor_pairs", type=NATURAL, default=16,
                   help="validation pairs for the per-epoch planning signals (0: none)")
    t.add_argument("--monitor-episodes", dest="monitor_episodes", type=NATURAL, default=8,
                   help="of them, protocol episodes run in the simulator each epoch to pick best.json")
    t.add_argument("--batch-size", dest="batch_size", type=COUNT, help="windows per step (None: the preset's)")
    t.add_argument("--lr", type=float, help="peak learning rate (None: the preset's)")
    t.add_argument("--steps-per-epoch", dest="steps_per_epoch", type=COUNT,
                   help="optimiser steps per epoch (None: one pass over the training windows)")
    t.add_argument("--seed", type=NATURAL, help="seed of the initialisation and the window draws (None: the preset's)")
    t.add_argument("--fps-start", dest="fps_start", choices=("first", "random"),
                   help="where FPS starts while training (None: the preset's, 'first' as the paper; 'random' "
                   "shows the encoder many centre sets of each scan)")
    t.add_argument("--windows-per-clip", dest="windows_per_clip", type=COUNT,
                   help="point models: cut this many overlapping windows from each sampled clip, so a "
                   "batch encodes fewer clouds (None: the preset's, 1: independent windows)")
    t.add_argument("--tokens", type=COUNT, default=None,
                   help="point models: FPS centres per cloud (None: the preset's; the paper's are in docs/models.md)")
    t.add_argument("--min-height", dest="min_height", type=float, default=None,
                   help="point models: drop the returns less than this many metres above the scene's "
                   "ground plane before tokenizing (None: every return, as the paper; docs/models.md)")
    t.add_argument("--frozen-encoder", dest="frozen_encoder", action="store_const", const=True, default=None,
                   help="point models: train only the predictor, on latents of the --init-from model's frozen "
                   "encoder, cached once under OUT/latents (a step costs milliseconds, not seconds)")
    t.add_argument("--predictor-depth", dest="predictor_depth", type=COUNT, default=None,
                   help="point models: predictor blocks (None: the preset's); a --frozen-encoder stage may "
                   "deepen its --init-from model's predictor, the added blocks starting as the identity")
    t.add_argument("--rollout-steps", dest="rollout_steps", type=NATURAL, default=None,
                   help="with --frozen-encoder: also train the predictor on its own open-loop rollout over "
                   "this many blocks, as CEM scores plans (None: the preset's 0, one-step targets only)")
    t.add_argument("--max-steps", type=COUNT, default=None,
                   help="stop after this many steps in all, keeping the learning-rate schedule of --epochs")
    t.add_argument("--sigreg-weight", dest="sigreg_weight", type=float, default=None,
                   help="point-lewm: weight of the SIGReg term (None: the paper's 0.09)")
    t.add_argument("--sigreg-projections", dest="sigreg_projections", type=COUNT, default=None,
                   help="point-lewm: random directions of the SIGReg statistic (None: the preset's; "
                   "the paper's 1,024, the CPU preset's 256)")
    t.add_argument("--sigreg-frames", dest="sigreg_frames", type=COUNT, default=None,
                   help="point-lewm: frames drawn independently each step and encoded for SIGReg's "
                   "statistic alone (None: the statistic over the windows' latents, as the paper)")
    t.add_argument("--encoder-lr-scale", dest="encoder_lr_scale", type=float, default=None,
                   help="point models: the encoder's learning rate as a multiple of --lr (None: 1, one rate "
                   "for every part, as the paper)")
    t.add_argument("--monitor-probe", dest="monitor_probe", type=NATURAL, default=0,
                   help="frames (every 40th of each episode, at most this many) whose privileged state "
                   "a ridge probe reads from the latent at every epoch's end, logged as probe_<property> "
                   "(0: none)")
    _trust_flag(t)
    t.set_defaults(func=_cmd_train)

    e = command("eval", help="success rates on the paper's start-goal protocol")
    e.add_argument("--data", required=True, help="dataset folder the start and goal frames come from")
    e.add_argument("--ckpt", help="model.json of a trained world model (not needed for --policy random)")
    e.add_argument("--policy", choices=["mpc", "random"], default="mpc",
                   help="latent MPC with --ckpt, or uniform random actions (the baseline)")
    e.add_argument("--planner", choices=["ours", "torchrl-cem", "mppi"], default="ours",
                   help="our CEM, TorchRL's CEMPlanner or its MPPIPlanner, all on the paper's settings")
    e.add_argument("--seeds", default="10", help="a count N (the first N of the paper's seeds 1, 25, 35, "
                   "36, 40, 42, 65, 80, 83, 99) or an explicit comma-separated list")
    e.add_argument("--episodes", type=COUNT, default=50, help="start-goal pairs per seed")
    e.add_argument("--budget", type=COUNT, default=50, help="env steps per episode")
    e.add_argument("--workers", type=COUNT, default=1, help="processes, each running whole episodes")
    _batch_flag(e)
    e.add_argument("--out", default=None, help="output folder (None: eval/ and a name from the model or policy)")
    e.add_argument("--noise", type=float, default=0.0,
                   help="range noise, a fraction of the frame's extent (paper: 0.0025, 0.005)")
    e.add_argument("--dropout", type=float, default=0.0, help="share of returns turned into misses (paper: 0.25, 0.5)")
    e.add_argument("--scope", choices=("obs", "both"), default="obs",
                   help="degrade the observed scans only, or the goal scan too")
    e.add_argument("--goal", choices=("cloud", "target"), default="cloud",
                   help="goal latent from the goal scan, or from the 3-D goal target through --goal-ckpt")
    e.add_argument("--goal-ckpt", dest="goal_ckpt", default=None,
                   help="head.json of a target head trained for --ckpt (pcjepa train-goal)")
    _backbone_flag(e)
    _trust_flag(e)
    e.set_defaults(func=_cmd_eval)

    tg = command("train-goal", help="train a target-to-latent head on a world model's frozen latents")
    tg.add_argument("--ckpt", required=True, help="model.json of the world model the head serves")
    tg.add_argument("--data", required=True, help="dataset folder of the model's scene")
    tg.add_argument("--out", required=True, help="run folder: head.json/.safetensors, latents/, trainer.pt, log")
    tg.add_argument("--head", choices=("mlp", "shortcut"), default="mlp",
                    help="residual MLP (conditional mean) or one-step shortcut flow model (a sample)")
    tg.add_argument("--use-z", dest="use_z", action="store_true", help="condition on the current latent z_t")
    tg.add_argument("--preset", choices=("cpu", "paper"), default="cpu",
                    help="head and training sizes: the paper's, or a small one that trains on CPUs")
    tg.add_argument("--episodes", type=COUNT, default=None,
                    help="encode this many episodes, drawn by --seed (None: all)")
    tg.add_argument("--epochs", type=COUNT, help="epochs (None: the preset's)")
    tg.add_argument("--batch-size", dest="batch_size", type=COUNT, help="pairs per step (None: the preset's)")
    tg.add_argument("--seed", type=NATURAL, help="seed of the episode draw, pairs and initialisation (None: 0)")
    tg.add_argument("--cache", default=None,
                    help="latent cache folder (None: OUT/latents); heads of one model and dataset can share one")
    tg.add_argument("--resume", action="store_true", help="continue the run in --out")
    _backbone_flag(tg)
    _trust_flag(tg)
    tg.set_defaults(func=_cmd_train_goal)

    dg = command("degrade", help="the sensor-degradation sweep (paper Table 3) on the same lists")
    dg.add_argument("--ckpt", required=True, help="model.json of a trained world model")
    dg.add_argument("--data", required=True, help="dataset folder the start and goal frames come from")
    dg.add_argument("--planner", choices=("ours", "torchrl-cem", "mppi"), default="ours", help="as for pcjepa eval")
    dg.add_argument("--seeds", default="10", help="as for pcjepa eval")
    dg.add_argument("--episodes", type=COUNT, default=50, help="start-goal pairs per seed")
    dg.add_argument("--workers", type=COUNT, default=1, help="processes, each running whole episodes")
    _batch_flag(dg)
    dg.add_argument("--conditions", default=None,
                    help="comma-separated condition folders to run (e.g. noise0.25pct-obs,noise0.5pct-obs; "
                         "clean is always run); the default is all nine")
    dg.add_argument("--out", default="degrade", help="folder for the table, the plot and one eval per condition")
    _trust_flag(dg)
    dg.set_defaults(func=_cmd_degrade)

    pr = command("probe", help="ridge and MLP probes from a model's latent to privileged state")
    pr.add_argument("--ckpt", required=True, help="model.json of a trained world model")
    pr.add_argument("--data", required=True, help="dataset folder of the model's scene")
    pr.add_argument("--out", default="probe", help="folder for probe.md/.csv/.png and the latent cache")
    pr.add_argument("--every", type=COUNT, default=10, help="probe every N-th frame of each episode")
    pr.add_argument("--seed", type=NATURAL, default=0, help="episode split and MLP initialisation")
    pr.add_argument("--batch-size", dest="batch_size", type=COUNT, default=64, help="clouds per encoder call")
    pr.add_argument("--mlp-epochs", dest="mlp_epochs", type=COUNT, default=200,
                    help="most epochs of each MLP probe (the cosine schedule's length; early stopping)")
    pr.add_argument("--device", default="cpu", help="torch device that encodes the frames")
    _backbone_flag(pr)
    _trust_flag(pr)
    pr.set_defaults(func=_cmd_probe)

    at = command("attention", help="CLS attention rollout drawn on a scan beside the simulator view")
    at.add_argument("--ckpt", required=True, help="model.json of a trained world model")
    at.add_argument("--env", default=None, help="scene to scan (default: the checkpoint's)")
    at.add_argument("--out", default="attn.png", help="PNG to write")
    at.add_argument("--seed", type=NATURAL, default=0, help="env seed: which start state is scanned")
    at.add_argument("--starts", type=COUNT, default=1,
                    help="start states (env seeds SEED, SEED+1, ...) whose shares are averaged and written "
                         "to OUT's .json; the picture shows the first")
    _trust_flag(at)
    at.set_defaults(func=_cmd_attention)

    cp = command("compare", help="paired t-test and TOST of two pcjepa eval outputs on the same lists")
    cp.add_argument("a", help="an eval output folder (or its results.json), or a pcjepa degrade folder: two "
                              "sweeps compare each condition's share of each model's own clean success")
    cp.add_argument("b", help="another one, evaluated on the same start-goal lists")
    cp.add_argument("--margin", type=float, default=10.0, help="TOST equivalence margin in points (positive)")
    cp.add_argument("--plot", default=None, help="PNG of both evaluations' success per seed")
    cp.set_defaults(func=_cmd_compare)
    return p


# What the library raises, with a message naming the file and the problem, for inputs it refuses:
# bad values and files (ValueError), paths that are missing, existing, unwritable or on a full disk
# (OSError), non-finite numbers that stop a run (FloatingPointError). Anything else is a bug and
# keeps its traceback.
EXPECTED_ERRORS = (ValueError, OSError, FloatingPointError)


def main(argv: list[str] | None = None) -> int:
    """Run one command; an expected error is one line on stderr and exit status 2."""
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except EXPECTED_ERRORS as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"pcjepa {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
