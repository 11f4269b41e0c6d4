"""Offline training of the world models on a dataset folder (docs/models.md).

Point-LeWM and Point-Delta-JEPA train end to end on windows of clouds; with
``TrainConfig.frozen_encoder`` a second stage trains only their predictor, on the cached latents of
an ``init_from`` model's frozen encoder (windows aligned to the frameskip, so a fifth of the frames
is encoded, once, into ``out/latents``). The token models (Vox-WM, frozen-wm) fit their canonical
frame on the dataset's scans, compute every frame's frozen grid once into a resumable cache
(``out/tokens`` unless ``token_cache`` names a shared one), and train only the predictor on windows
of those grids.

AdamW with 1 % linear warmup then cosine decay over ``schedule_epochs`` (the run may stop earlier,
at ``epochs``), gradient clipping, bf16 autocast (``TrainConfig.precision``), tqdm progress. Every
epoch appends to ``log.jsonl`` a held-out validation loss on episode-disjoint windows, a collapse
monitor (per-dimension latent std, the SIGReg statistic, effective rank) and the planning signals of
:class:`~torchrl_pcjepa.monitor.PlanningMonitor` on validation pairs; the checkpoint that plans best
is kept as ``best`` beside the last one, ``model``. Checkpoints are written atomically:
``model.safetensors`` + ``model.json`` (what a user loads) and ``trainer.pt`` (optimiser, schedule,
sampler and RNG state, tensors and plain values only, read with ``weights_only=True`` so a run folder
cannot execute code), so ``resume=True`` continues a killed run from its last checkpoint exactly;
``init_from`` starts from a saved model's weights with a fresh optimiser and schedule. Several
processes under ``torchrun`` train data-parallel (DDP, NCCL on GPUs, gloo on CPUs); rank 0 writes.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import pickle
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from torchrl_pcjepa.paths import recorded_path
from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.data.dataset import ranges_to_cloud, open_dataset
from torchrl_pcjepa.data.latents import encode_rows
from torchrl_pcjepa.data.windows import LatentWindows, TrainingWindows, aligned_rows, split_episodes
from torchrl_pcjepa.models.checkpoint import build_world_model, config_from_dict, load_world_model, save_world_model
from torchrl_pcjepa.models.config import WorldModelConfig
from torchrl_pcjepa.models.jepa import PointJEPA
from torchrl_pcjepa.models.token_wm import TokenWorldModelConfig, fit_canonical_frame
from torchrl_pcjepa.models.objectives import sigreg
from torchrl_pcjepa.monitor import PlanningMonitor, ProbeMonitor
from torchrl_pcjepa.progress import progress_bar

__all__ = ["train", "calibrated", "collapse_monitor", "warmup_cosine", "precision_context"]


def warmup_cosine(total: int, warmup: float):
    """Learning-rate factor per step: linear warmup over ``warmup`` of the run, then cosine to 0."""
    w = max(1, int(round(total * warmup)))

    def factor(step: int) -> float:
        if step < w:
            return (step + 1) / w
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - w) / max(1, total - w))))

    return factor


def effective_rank(z: torch.Tensor) -> float:
    """exp(entropy) of the normalised singular values of centred latents ``(B, D)``."""
    s = torch.linalg.svdvals(z - z.mean(0))
    p = s / s.sum().clamp_min(1e-12)
    return float(torch.exp(-(p * p.clamp_min(1e-12).log()).sum()))


def collapse_monitor(z: torch.Tensor) -> dict:
    """Collapse diagnostics of latents ``(B, D)``: std per dimension, SIGReg, effective rank."""
    std = z.std(0)
    g = torch.Generator(device=z.device).manual_seed(0)
    return {"latent_std_mean": float(std.mean()), "latent_std_min": float(std.min()),
            "sigreg": float(sigreg(z, generator=g)), "effective_rank": effective_rank(z)}


def calibrated(model, windows: TrainingWindows, batches: int = 8):
    """A copy in eval mode whose BatchNorm statistics are recomputed on ``batches`` training batches.

    The projectors' running averages lag the batch statistics while the encoder still moves (at the
    CPU preset's learning rate eval-mode losses were 10× the train-mode ones), so the latents a
    planner sees are normalised with statistics of the weights being saved. The sampler and RNG
    states are restored afterwards, so training continues unchanged.
    """
    m = copy.deepcopy(model).train()
    # Only the norms that train: a frozen encoder's projector keeps the statistics it was saved with.
    norms = [bn for bn in m.modules() if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm) and bn.training]
    if not norms:
        return m.eval()  # a token model: nothing to calibrate
    for bn in norms:
        bn.reset_running_stats()
        bn.momentum = None  # a plain average over the calibration batches
    state, rng = windows.sampler.generator.get_state(), torch.get_rng_state()
    with torch.no_grad():
        for _ in range(batches):
            m.loss(windows.sample().to(next(m.parameters()).device))
    windows.sampler.generator.set_state(state)
    torch.set_rng_state(rng)  # dropout drew from it
    return m.eval()


def precision_context(precision: str, device_type: str = "cpu"):
    """The autocast context a training step runs its forward pass in: ``"bf16"`` or ``"fp32"``."""
    if precision not in ("bf16", "fp32"):
        raise ValueError(f"precision must be 'bf16' or 'fp32', got {precision!r}")
    return torch.autocast(device_type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()


def _distributed() -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _state(path: Path):
    """The trainer state in ``path``, read without running any code it may carry."""
    if not path.exists():
        return None
    try:
        return torch.load(path, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as err:
        raise ValueError(f"{path} is not a trainer state this version wrote (refused to load: "
                         f"{str(err).splitlines()[0]})") from None


# Objective settings that shape only the training signal: a run may change them and start from a
# model trained under others (the SIGReg batch statistic's weight and projections, say).
TRAINING_ONLY = ("sigreg_weight", "sigreg_projections", "sigreg_knots")


def _model_parts(cfg: dict) -> dict:
    """What defines the function a model computes, in JSON's types (a card's tuples are lists).

    Floats are rounded to 12 significant digits: a ground plane derived from the scene by another
    MuJoCo build differs in the last bit and describes the same model.
    """
    parts = {k: v for k, v in _rounded(json.loads(json.dumps(cfg))).items() if k not in ("train", "preset")}
    if "objective" in parts:
        parts["objective"] = {k: v for k, v in parts["objective"].items() if k not in TRAINING_ONLY}
    return parts


def _rounded(v):
    if isinstance(v, float):
        return float(f"{v:.12g}")
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return [_rounded(x) for x in v] if isinstance(v, list) else v


def _load_init(model: torch.nn.Module, init, cfg, frozen: bool, name) -> None:
    """Load an ``--init-from`` model's weights into ``model``.

    Only the training settings may differ, except that a frozen-encoder stage may give the
    predictor more blocks than the loaded one: its first blocks are the loaded ones and the added
    blocks start as the identity (their AdaLN-zero gates are zero), so the stage starts from the
    loaded model's function and trains the extra depth from there.
    """
    have, want = _model_parts(init.card["config"]), _model_parts(cfg.to_dict())
    loaded_depth = have.get("predictor", {}).get("depth")
    deeper = (frozen and loaded_depth is not None and want["predictor"]["depth"] > loaded_depth
              and {**have, "predictor": {**have["predictor"], "depth": want["predictor"]["depth"]}} == want)
    if have != want and not deeper:
        raise ValueError(f"--init-from {name}: that model's configuration differs from this run's "
                         "(only the training settings may change, and a --frozen-encoder stage may "
                         "deepen the predictor)")
    if not deeper:
        model.load_state_dict(init.model.state_dict())
        return
    missing, unexpected = model.load_state_dict(init.model.state_dict(), strict=False)
    added = tuple(f"predictor.blocks.{i}." for i in range(loaded_depth, want["predictor"]["depth"]))
    if unexpected or not all(k.startswith(added) for k in missing):
        raise ValueError(f"--init-from {name}: its weights do not match its configuration "
                         f"(missing {missing[:3]}, unexpected {unexpected[:3]})")


def _load_encoder(model: torch.nn.Module, init, cfg, name) -> None:
    """Start ``model``'s encoder and projector from those of another point model ``init``.

    The two may differ in objective, predictor and training (a Point-Delta-JEPA started from a
    Point-LeWM's latent space, say), not in the encoder: the latent must be the function the loaded
    weights compute. The action embedder, predictor and action decoder start fresh.
    """
    if not isinstance(init.model, PointJEPA):
        raise ValueError(f"--encoder-from {name}: not a point model (its encoder is a frozen grid)")
    have, want = _model_parts(init.card["config"]), _model_parts(cfg.to_dict())
    if have["scene"] != want["scene"]:
        raise ValueError(f"--encoder-from {name}: a {have['scene']} model, this run is {want['scene']}")
    if have["encoder"] != want["encoder"]:
        raise ValueError(f"--encoder-from {name}: its encoder differs from this run's "
                         f"({have['encoder']} against {want['encoder']})")
    if have["predictor"]["projector_hidden"] != want["predictor"]["projector_hidden"]:
        raise ValueError(f"--encoder-from {name}: its projector is {have['predictor']['projector_hidden']} "
                         f"wide, this run's {want['predictor']['projector_hidden']}")
    model.encoder.load_state_dict(init.model.encoder.state_dict())
    model.projector.load_state_dict(init.model.projector.state_dict())


# Card entries that say how a loaded encoder's latent was learnt (scripts/supervised_ceiling.py
# writes "supervised_state"): every model trained from that encoder carries them, so a card never
# hides that its latent was fitted to the simulator's state.
INHERITED = ("supervised_state",)


def _lineage(card: dict) -> dict:
    return {k: card[k] for k in INHERITED if k in card}


def _score(row: dict) -> tuple:
    """Checkpoints rank by simulated planning success, then by open-loop error (lower is better)."""
    return (row.get("success", 0.0), -row.get("open_loop_error", math.inf))


def train(cfg: WorldModelConfig | TokenWorldModelConfig, data, out, resume: bool = False,
          device: str | None = None, max_steps: int | None = None, val_batches: int = 4,
          checkpoint_every: int = 200, progress: bool = True, init_from=None, monitor_pairs: int = 16,
          monitor_episodes: int = 8, token_cache=None, encoder_from=None, monitor_probe: int = 0,
          trust: bool = False) -> dict:
    """Train ``cfg`` on the dataset folder ``data`` into the run folder ``out``; return the last log row.

    ``max_steps`` stops early (the schedule still spans the whole run), for tests and smoke runs.
    ``init_from`` (a model card) starts from that model's weights, with a fresh optimiser and
    schedule, for a run that continues a committed checkpoint whose trainer state is gone.
    ``monitor_pairs`` validation pairs (0: no planning signals) and ``monitor_episodes`` simulated
    protocol episodes per epoch choose the ``best`` checkpoint. ``encoder_from`` (a point model's
    card) starts only the encoder and its projector from that model, whatever its objective, for a
    run that keeps a latent space another objective found (with ``frozen_encoder``, a predictor
    stage on that encoder). ``monitor_probe`` frames (0: none) are probed at every epoch's end, and
    each property's ridge R² is logged as ``probe_<property>`` (:class:`~torchrl_pcjepa.monitor.ProbeMonitor`).
    ``token_cache``: where a token
    model's per-frame grids are cached (default ``out/tokens``; one cache serves every run on the
    same dataset and grid). ``trust`` loads ``init_from`` and ``encoder_from`` cards whose
    ``card_sha256`` is missing or does not match. A non-finite loss stops the run before the step
    is applied.
    """
    rank, world = _distributed()
    device = torch.device(device or (f"cuda:{rank % torch.cuda.device_count()}"
                                     if torch.cuda.is_available() else "cpu"))
    out = Path(out)
    ds = open_dataset(data)
    ds.check_scene(cfg.scene)
    if 5 * ds.meta.action_dim != cfg.predictor.action_dim:
        raise ValueError(f"dataset actions have {ds.meta.action_dim} values, the model expects blocks "
                         f"of {cfg.predictor.action_dim} (5 × {cfg.predictor.action_dim // 5})")
    t = cfg.train
    if (out / "trainer.pt").exists() and not resume:
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose "
                              "another --out")
    token = isinstance(cfg, TokenWorldModelConfig)
    if token and not cfg.tokens.fitted:
        cfg = fit_canonical_frame(cfg, _spread_clouds(ds))
    torch.manual_seed(t.seed + rank)
    model = build_world_model(cfg).to(device)
    if token and t.windows_per_clip != 1:
        raise ValueError("windows_per_clip saves encoder passes of Point-LeWM and Point-Delta-JEPA; "
                         "a token model reads cached grids and trains on independent windows")
    frozen = not token and t.frozen_encoder
    if frozen and t.windows_per_clip != 1:
        raise ValueError("windows_per_clip saves encoder passes; a frozen encoder's latents are cached, "
                         "so its windows are drawn independently (windows_per_clip 1)")
    if t.sigreg_frames and (token or frozen or cfg.objective.kind != "sigreg"):
        raise ValueError("sigreg_frames feeds Point-LeWM's SIGReg term while its encoder trains; this run "
                         "has no such term")
    if t.rollout_steps and not frozen:
        raise ValueError("rollout_steps trains the predictor stage (a frozen point encoder's cached latents); "
                         "end to end each window would encode its rollout's frames too")
    saved = _state(out / "trainer.pt") if resume else None
    if frozen and init_from is None and encoder_from is None and saved is None:
        raise ValueError("frozen_encoder trains a predictor on the encoder of an --init-from (or --encoder-from) model; "
                         "name the model whose encoder to freeze")
    if init_from is not None and encoder_from is not None:
        raise ValueError("--init-from loads a whole model and --encoder-from its encoder alone: name one")
    if encoder_from is not None and token:
        raise ValueError("--encoder-from starts a point model's encoder; a token model's grid is not learnt")
    # With --resume the run's own state wins; --init-from (or --encoder-from) applies when there is
    # none yet, so one command both starts a continuation and resumes it after a kill.
    lineage = {} if saved is None else saved.get("lineage", {})
    if init_from is not None and saved is None:
        init = load_world_model(init_from, trust=trust)
        _load_init(model, init, cfg, frozen, init_from)
        lineage = _lineage(init.card)
    if encoder_from is not None and saved is None:
        init = load_world_model(encoder_from, trust=trust)
        _load_encoder(model, init, cfg, encoder_from)
        lineage = _lineage(init.card)
    if saved is not None:
        # Through from_dict, so that a run saved before a setting existed compares with its default.
        if config_from_dict(saved["config"]).to_dict() != cfg.to_dict():
            raise ValueError(f"--resume: {out} was started with another configuration")
        model.load_state_dict(saved["model"])  # before encoding: a frozen encoder's latents are its own
    if token:
        grids = encode_rows(model, ds, np.arange(len(ds)), token_cache or out / "tokens",
                            {"model": cfg.model, "tokens": asdict(cfg.tokens), "dataset": str(ds.folder)},
                            progress=progress and rank == 0)
        windows = LatentWindows(ds, grids, t.window, "train", t.batch_size, t.val_fraction, t.seed + rank)
        val = LatentWindows(ds, grids, t.window, "val", t.batch_size, t.val_fraction, t.seed)
    elif frozen:
        latents = _frozen_latents(model, ds, out / "latents", progress and rank == 0)
        frames = max(t.window, model.context + t.rollout_steps)  # the window already holds context + 1
        windows = LatentWindows(ds, latents, frames, "train", t.batch_size, t.val_fraction, t.seed + rank,
                                aligned=True)
        val = LatentWindows(ds, latents, frames, "val", t.batch_size, t.val_fraction, t.seed, aligned=True)
    else:
        windows = TrainingWindows(ds, t.window, "train", t.batch_size, t.val_fraction, t.seed + rank,
                                  windows_per_clip=t.windows_per_clip)
        val = TrainingWindows(ds, t.window, "val", t.batch_size, t.val_fraction, t.seed)
    # an epoch draws each valid window (or clip) start about once
    steps_per_epoch = t.steps_per_epoch or max(1, len(windows.sampler) // (windows.clips * world))
    total = t.epochs * steps_per_epoch
    schedule = (t.schedule_epochs or t.epochs) * steps_per_epoch
    if schedule < total:
        raise ValueError(f"schedule_epochs {t.schedule_epochs} is shorter than the {t.epochs} epochs run")
    if not t.encoder_lr_scale > 0:
        raise ValueError(f"encoder_lr_scale must be > 0, got {t.encoder_lr_scale}")
    if t.encoder_lr_scale != 1.0 and (token or frozen):
        raise ValueError("encoder_lr_scale sets the learning rate of a point encoder that trains; "
                         "this run's encoder is frozen or not learnt")
    trainable = [p for p in model.parameters() if p.requires_grad]
    groups: list = trainable
    if t.encoder_lr_scale != 1.0:
        # One group per rate; a run at one rate keeps the single group its trainer.pt was saved with.
        encoder = {id(p) for p in model.encoder.parameters()}
        groups = [{"params": [p for p in trainable if id(p) in encoder], "lr": t.lr * t.encoder_lr_scale},
                  {"params": [p for p in trainable if id(p) not in encoder], "lr": t.lr}]
    opt = torch.optim.AdamW(groups, lr=t.lr, weight_decay=t.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(schedule, t.warmup))
    step, best = 0, None
    if resume and saved is None and rank == 0:
        # A kill before the first trainer.pt was complete leaves nothing to resume: start over.
        print(f"--resume: {out} holds no trainer.pt (no checkpoint was completed); starting from step 0",
              file=sys.stderr)
    if saved is not None:
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        if len(saved["rngs"]) != world:
            raise ValueError(f"--resume: {out} was trained by {len(saved['rngs'])} processes, not {world}")
        sampler_rng, torch_rng = saved["rngs"][rank]
        windows.sampler.generator.set_state(sampler_rng)
        torch.set_rng_state(torch_rng)
        if isinstance(model, PointJEPA):
            model.encoder.calls.fill_(saved["encoder_calls"])
        step = saved["step"]
        best = tuple(saved["best"]) if saved.get("best") is not None else None
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    autocast = precision_context(t.precision, device.type)
    monitor = None
    if monitor_pairs and rank == 0:
        _, val_ids = split_episodes(len(ds.meta.episodes), t.val_fraction, t.seed)
        monitor = PlanningMonitor(ds, val_ids, pairs=monitor_pairs, sim_episodes=monitor_episodes,
                                  seed=t.seed)
    # Probes of the latent at every epoch's end, on frames of all episodes (--monitor-probe).
    probes = ProbeMonitor(ds, frames=monitor_probe, seed=t.seed) if monitor_probe and rank == 0 else None
    stats = (torch.tensor(ds.meta.action_mean, dtype=torch.float32),
             torch.tensor(ds.meta.action_std, dtype=torch.float32))
    log_path = out / "log.jsonl"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if log_path.exists():
            _drop_rows_after(log_path, step)
    stop = min(total, max_steps) if max_steps else total
    bar = progress_bar(total=stop, initial=step, desc=f"training {cfg.model} on {cfg.scene}",
               disable=not progress or rank != 0)
    row: dict = {}
    t0 = time.time()
    while step < stop:
        model.train()
        batch = windows.sample().to(device)
        with autocast:
            # Only Point-LeWM takes extra SIGReg frames (checked above); token models take the batch alone.
            if t.sigreg_frames:
                losses = net(batch, windows.sample_frames(t.sigreg_frames).to(device))
            else:
                losses = net(batch)
        if not torch.isfinite(losses["loss"]):
            raise FloatingPointError(f"{out}: the training loss is {losses['loss'].item()} at step {step + 1}; "
                                     "the run stops before applying it (the last checkpoint is kept)")
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        bar.set_postfix({k: f"{v.item():.4f}" for k, v in losses.items() if k != "latents"})
        end_of_epoch = step % steps_per_epoch == 0 or step == stop
        calib = None
        if end_of_epoch:
            calib = calibrated(model, windows)
            row = {"step": step, "epoch": step / steps_per_epoch, "lr": sched.get_last_lr()[-1],
                   "grad_norm": float(grad), "seconds": time.time() - t0,
                   **{f"train_{k}": v.item() for k, v in losses.items() if k != "latents"},
                   **_validate(calib, val, val_batches, device, autocast)}
            if probes is not None:
                row.update(probes(copy.deepcopy(calib)))
            if monitor is not None:
                rng = torch.get_rng_state()  # simulated episodes seed the global generator
                row.update(monitor(copy.deepcopy(calib).cpu(), *stats))
                torch.set_rng_state(rng)
                if best is None or _score(row) > best:
                    best = _score(row)
                    save_world_model(out / "best", calib, *stats, step=step, dataset=recorded_path(ds.folder),
                                     planning=_planning(row), **lineage)
            if rank == 0:
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
        if end_of_epoch or step % checkpoint_every == 0:
            rngs = _gather((windows.sampler.generator.get_state(), torch.get_rng_state()), world)
            if rank == 0:
                _checkpoint(out, model, calib or calibrated(model, windows), opt, sched, rngs, ds, cfg,
                            step, best, lineage)
    bar.close()
    if world > 1:
        dist.barrier()
    return row


def _frozen_latents(model: PointJEPA, ds, cache: Path, progress: bool) -> torch.Tensor:
    """Latents ``(len(ds), D)`` of the frozen encoder, encoded in eval mode (as planning encodes)
    for the :func:`aligned_rows` and cached resumably under ``cache``; the other rows are NaN."""
    parts = [model.encoder.state_dict(), model.projector.state_dict()]
    digest = hashlib.sha256(b"".join(v.detach().cpu().numpy().tobytes() for part in parts
                                     for v in part.values())).hexdigest()
    rows = aligned_rows(ds, model.cfg.predictor.frameskip)
    z = encode_rows(model.eval(), ds, rows.numpy(), cache,
                    {"model": model.cfg.model, "encoder_sha256": digest, "dataset": str(ds.folder)},
                    progress=progress)
    model.train()
    latents = torch.full((len(ds), z.shape[1]), math.nan)
    latents[rows] = torch.from_numpy(z)
    return latents


def _validate(model, val, batches, device, autocast) -> dict:
    sums: dict = {}
    zs = []
    gen_state, rng = val.sampler.generator.get_state(), torch.get_rng_state()
    val.sampler.generator.manual_seed(0)  # the same validation windows every epoch
    torch.manual_seed(0)  # and the same rollout history lengths
    with torch.no_grad(), autocast:
        for _ in range(batches):
            out = model.loss(val.sample().to(device))
            for k, v in out.items():
                if k != "latents":
                    sums[k] = sums.get(k, 0.0) + float(v) / batches
            zs.append(out["latents"][:, 0].float())
    val.sampler.generator.set_state(gen_state)
    torch.set_rng_state(rng)
    return {**{f"val_{k}": v for k, v in sums.items()}, **collapse_monitor(torch.cat(zs))}


def _spread_clouds(ds, frames: int = 64) -> torch.Tensor:
    """``frames`` scans spread evenly over the dataset: what a token model's canonical frame is fitted on."""
    rows = torch.linspace(0, len(ds) - 1, min(frames, len(ds))).long()
    return ranges_to_cloud(ds.frames["ranges"][rows], ds.directions())


def _gather(obj, world: int) -> list:
    """Every rank's ``obj``, in rank order (each process samples its own windows)."""
    if world == 1:
        return [obj]
    out = [None] * world
    dist.all_gather_object(out, obj)
    return out


def _planning(row: dict) -> dict:
    keys = ("success", "open_loop_error", "data_cost", "plan_cost", "plan_below_data", "action_spread", "val_pred")
    return {k: row[k] for k in keys if k in row}


def _drop_rows_after(log_path: Path, step: int) -> None:
    """Keep the log rows of steps the run resumes from (a kill between a log write and its
    checkpoint would otherwise leave those steps twice) and drop a line cut short by a kill."""
    kept = []
    for line in log_path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("step", 0) <= step:
            kept.append(line + "\n")
    atomic_write(log_path, lambda tmp: tmp.write_text("".join(kept)))


def _checkpoint(out, model, calib, opt, sched, rngs, ds, cfg, step, best, lineage) -> None:
    save_world_model(out / "model", calib, ds.meta.action_mean, ds.meta.action_std,
                     step=step, dataset=recorded_path(ds.folder), **lineage)
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "rngs": rngs, "step": step,
             "encoder_calls": int(model.encoder.calls) if isinstance(model, PointJEPA) else 0,
             "config": cfg.to_dict(), "best": None if best is None else list(best), "lineage": lineage}
    atomic_write(out / "trainer.pt", lambda tmp: torch.save(state, tmp))
