"""Physical latent probing (paper Appendix D, Tables 5–7): what privileged state a latent holds.

The probed representation is the latent the planner's cost compares, ``model.encode(cloud)`` (after
the projector). Every ``every``-th frame of each episode of a dataset is encoded once; the latents
are cached beside the outputs, one atomically written file per chunk, so a killed run resumes where
it stopped. Two probes per property regress the property from the latent on episode-disjoint
72/8/20 train/validation/test splits, so that no test frame comes from a trajectory a probe saw:

- **linear**: ridge regression on standardised features, closed form through one SVD, the weight λ
  chosen on the validation split over a logarithmic grid;
- **MLP**: latent → 512 → 512 → d with GELU, AdamW on a cosine schedule, the epoch with the lowest
  validation error kept (early stopping).

Reported are the test MSE in the property's own units and the pooled R² (one minus the summed
squared error over the summed squared deviation from the test mean, over all the property's values).
Angles enter as unit heading vectors ``(cos a, sin a)``, so no probe has to fit a wrap-around.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.paths import recorded_path
from torchrl_pcjepa.data.latents import encode_rows
from torchrl_pcjepa.progress import progress_bar
from torchrl_pcjepa.versions import package_versions

__all__ = ["Property", "PROPERTIES", "property_values", "probe_rows", "episode_splits", "RidgeProbe",
           "fit_ridge", "MLPProbe", "fit_mlp", "r2_score", "ProbeResult", "run_probes", "encode_rows",
           "probe", "format_probe_table"]

RIDGE_GRID = tuple(10.0 ** e for e in np.arange(-6, 6.01, 0.5))
SPLIT = (0.72, 0.08, 0.20)


# --------------------------------------------------------------------------------------------------
# what is probed


@dataclass(frozen=True)
class Property:
    """A privileged quantity: its name, unit, and how to read it from ``state`` and ``target`` rows."""

    name: str
    unit: str
    read: Callable[[np.ndarray, np.ndarray], np.ndarray]


def _headings(angles: np.ndarray) -> np.ndarray:
    """``(n, k)`` angles → ``(n, 2k)`` unit headings ``cos a1, sin a1, cos a2, ...``."""
    a = np.asarray(angles, np.float64).reshape(len(angles), -1)
    return np.stack([np.cos(a), np.sin(a)], -1).reshape(len(a), -1)


def _pusht_block_centre(state: np.ndarray) -> np.ndarray:
    """The T's centre of mass (px): its body origin, the middle of the bar's top edge, plus the
    centre of gravity turned by the block's angle."""
    from envs.pusht import BLOCK_COG

    a = np.asarray(state[:, 4], np.float64)
    c, s = np.cos(a), np.sin(a)
    gx, gy = BLOCK_COG
    return np.stack([state[:, 2] + c * gx - s * gy, state[:, 3] + s * gx + c * gy], -1)


def _cube_yaw(quat_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(quat_wxyz, np.float64).T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _cube_effector(state: np.ndarray) -> np.ndarray:
    """World position of ogbench's pinch site, by forward kinematics of each recorded state."""
    from envs import make_scene
    from envs.cube import EFFECTOR_SITE

    scene = make_scene("cube")
    return np.stack([scene.pose(s).site(EFFECTOR_SITE).xpos.copy() for s in state])


# State layouts (docs/scenes.md): Two-Room agent xy (px); Push-T agent xy, block xy, block angle, agent
# velocity (px, rad, px/s); Reacher qpos, qvel, with the elbow and fingertip as its target (sensor
# frame, m); Cube qpos (arm 0:6, gripper 6:14, cube 14:21 with a wxyz quaternion), qvel (arm 0:6).
# Probed together, a pooled R² is dominated by the values that vary most: the UR5e's last joint turns
# the gripper through ±2π while the others move a few tenths of a radian, so it is probed on its own.
PROPERTIES: dict[str, tuple[Property, ...]] = {
    "tworoom": (Property("agent position", "px", lambda s, t: s[:, 0:2]),),
    "pusht": (
        Property("agent position", "px", lambda s, t: s[:, 0:2]),
        Property("block position", "px", lambda s, t: s[:, 2:4]),
        # A latent that holds where the T's mass is but not which way it points reads its body
        # origin, 45 px off the centre along the heading, only partly.
        Property("block centre of mass", "px", lambda s, t: _pusht_block_centre(s)),
        Property("block angle (heading)", "unit vector", lambda s, t: _headings(s[:, 4])),
        Property("agent velocity", "px/s", lambda s, t: s[:, 5:7]),
    ),
    "reacher": (
        Property("joint angles (headings)", "unit vectors", lambda s, t: _headings(s[:, 0:2])),
        Property("joint velocities", "rad/s", lambda s, t: s[:, 2:4]),
        Property("elbow position", "m", lambda s, t: t[:, 0:3]),
        Property("fingertip position", "m", lambda s, t: t[:, 3:6]),
    ),
    "cube": (
        Property("arm joint angles 1-5 (headings)", "unit vectors", lambda s, t: _headings(s[:, 0:5])),
        # the two-finger gripper looks the same after a half turn about its axis
        Property("gripper yaw, mod 180° (heading of 2·wrist 3)", "unit vector",
                 lambda s, t: _headings(2 * s[:, 5])),
        Property("arm joint velocities", "rad/s", lambda s, t: s[:, 21:27]),
        Property("gripper opening", "rad", lambda s, t: s[:, 6:7]),
        Property("end-effector position", "m", lambda s, t: _cube_effector(s)),
        Property("cube position", "m", lambda s, t: s[:, 14:17]),
        # A resting cube looks the same every quarter turn about the vertical, so its raw yaw is
        # not identifiable from a scan; four times the yaw is.
        Property("cube yaw, mod 90° (heading of 4·yaw)", "unit vector",
                 lambda s, t: _headings(4 * _cube_yaw(s[:, 17:21]))),
    ),
}


def property_values(scene: str, state: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """``{property name: (n, d) float64}`` of a scene's properties for ``n`` recorded frames.

    Examples:
        >>> v = property_values("pusht", np.array([[10., 20., 30., 40., np.pi, 1., 2.]]), np.zeros((1, 9)))
        >>> v["block angle (heading)"].round(6).tolist(), v["agent velocity"].tolist()
        ([[-1.0, 0.0]], [[1.0, 2.0]])
    """
    if scene not in PROPERTIES:
        raise ValueError(f"no probe properties for scene {scene!r}; known: {', '.join(PROPERTIES)}")
    return {p.name: np.asarray(p.read(state, target), np.float64) for p in PROPERTIES[scene]}


# --------------------------------------------------------------------------------------------------
# frames and splits


def probe_rows(ds, every: int = 10) -> np.ndarray:
    """Dataset rows of every ``every``-th frame of each episode (its first frame included)."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    return np.flatnonzero(ds.frames["step"].numpy() % every == 0)


def episode_splits(episodes: np.ndarray, seed: int = 0,
                   fractions: tuple[float, float, float] = SPLIT) -> dict[str, np.ndarray]:
    """Boolean masks ``train``, ``val``, ``test`` over samples, splitting whole episodes.

    The episodes are shuffled with ``seed`` and cut in the given proportions; validation and test get
    at least one episode each, so a dataset needs three episodes or more.

    Examples:
        >>> s = episode_splits(np.repeat(np.arange(50), 4))
        >>> [int(s[k].sum()) // 4 for k in ("train", "val", "test")]
        [36, 4, 10]
    """
    ids = np.unique(episodes)
    if len(ids) < 3:
        raise ValueError(f"probing needs at least 3 episodes (train, validation and test are "
                         f"episode-disjoint); the dataset has {len(ids)}")
    ids = np.random.default_rng(seed).permutation(ids)
    n_val = max(1, round(fractions[1] * len(ids)))
    n_test = max(1, round(fractions[2] * len(ids)))
    parts = {"val": ids[:n_val], "test": ids[n_val:n_val + n_test], "train": ids[n_val + n_test:]}
    return {k: np.isin(episodes, parts[k]) for k in ("train", "val", "test")}


# --------------------------------------------------------------------------------------------------
# probes


def r2_score(y: np.ndarray, pred: np.ndarray) -> float:
    """Pooled R²: ``1 − Σ(y − ŷ)² / Σ(y − ȳ)²`` over all samples and dimensions.

    NaN when ``y`` does not vary.
    """
    sst = float(((y - y.mean(0)) ** 2).sum())
    return 1 - float(((y - pred) ** 2).sum()) / sst if sst > 0 else math.nan


def _standardiser(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sd = x.std(0)
    return x.mean(0), np.where(sd > 0, sd, 1.0)  # a constant feature carries nothing: leave it at 0


@dataclass
class RidgeProbe:
    """``ŷ = ((x − mean) / sd) @ coef + intercept``, the ridge weight ``lam`` chosen on validation."""

    mean: np.ndarray
    sd: np.ndarray
    coef: np.ndarray
    intercept: np.ndarray
    lam: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float64) - self.mean) / self.sd) @ self.coef + self.intercept


def fit_ridge(x_train, y_train, x_val, y_val, grid=RIDGE_GRID) -> RidgeProbe:
    """Ridge regression on standardised features, λ minimising the validation MSE over ``grid``.

    One SVD of the training features gives the solution for every λ:
    ``coef = V diag(s / (s² + λ)) Uᵀ (y − ȳ)``.

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> x = rng.normal(size=(200, 5)); y = x @ rng.normal(size=(5, 2)) + 3
        >>> p = fit_ridge(x[:150], y[:150], x[150:], y[150:])
        >>> bool(np.abs(p.predict(x[150:]) - y[150:]).max() < 1e-2)
        True
    """
    x_train, y_train = np.asarray(x_train, np.float64), np.asarray(y_train, np.float64)
    mean, sd = _standardiser(x_train)
    intercept = y_train.mean(0)
    u, s, vt = np.linalg.svd((x_train - mean) / sd, full_matrices=False)
    uty = u.T @ (y_train - intercept)
    xv = (np.asarray(x_val, np.float64) - mean) / sd
    best = None
    for lam in grid:
        coef = vt.T @ ((s / (s * s + lam))[:, None] * uty)
        mse = float(((xv @ coef + intercept - y_val) ** 2).mean())
        if best is None or mse < best[0]:
            best = (mse, lam, coef)
    return RidgeProbe(mean, sd, best[2], intercept, float(best[1]))


@dataclass
class MLPProbe:
    """A two-hidden-layer GELU MLP on standardised latents, predicting standardised targets."""

    net: nn.Module
    x_stats: tuple[np.ndarray, np.ndarray]
    y_stats: tuple[np.ndarray, np.ndarray]
    epoch: int  # the kept (best validation) epoch, counted from 1

    def predict(self, x: np.ndarray) -> np.ndarray:
        xs = (np.asarray(x, np.float64) - self.x_stats[0]) / self.x_stats[1]
        with torch.no_grad():
            out = self.net(torch.as_tensor(xs, dtype=torch.float32)).double().numpy()
        return out * self.y_stats[1] + self.y_stats[0]


def fit_mlp(x_train, y_train, x_val, y_val, hidden: int = 512, epochs: int = 200, patience: int = 25,
            batch_size: int = 256, lr: float = 1e-3, weight_decay: float = 1e-4, seed: int = 0) -> MLPProbe:
    """Train ``latent → hidden → hidden → d`` (GELU) and keep the epoch with the lowest validation MSE.

    The cosine schedule spans ``epochs``; training stops once ``patience`` epochs pass without a
    better validation error.
    """
    x_train, y_train, x_val, y_val = (np.asarray(a, np.float64) for a in (x_train, y_train, x_val, y_val))
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xs, ys = _standardiser(x_train), _standardiser(y_train)
    xt = torch.as_tensor((x_train - xs[0]) / xs[1], dtype=torch.float32)
    yt = torch.as_tensor((y_train - ys[0]) / ys[1], dtype=torch.float32)
    xv = torch.as_tensor((x_val - xs[0]) / xs[1], dtype=torch.float32)
    yv = torch.as_tensor((y_val - ys[0]) / ys[1], dtype=torch.float32)
    net = nn.Sequential(nn.Linear(xt.shape[1], hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                        nn.Linear(hidden, yt.shape[1]))
    steps = -(-len(xt) // batch_size)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps)
    # validation error in native units, so that every output dimension counts as in the report
    w = torch.as_tensor(ys[1] ** 2, dtype=torch.float32)
    best = (math.inf, 0, None)
    for epoch in range(1, epochs + 1):
        net.train()
        for idx in torch.randperm(len(xt), generator=g).split(batch_size):
            loss = nn.functional.mse_loss(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        net.eval()
        with torch.no_grad():
            val = float((((net(xv) - yv) ** 2) * w).mean())
        if val < best[0]:
            best = (val, epoch, {k: v.clone() for k, v in net.state_dict().items()})
        elif epoch - best[1] >= patience:
            break
    net.load_state_dict(best[2])
    return MLPProbe(net.eval(), xs, ys, best[1])


@dataclass
class ProbeResult:
    """Test MSE (in the property's units) and pooled R² of both probes for one property."""

    property: str
    unit: str
    dims: int
    linear_mse: float
    linear_r2: float
    ridge_lambda: float
    mlp_mse: float
    mlp_r2: float
    mlp_epoch: int


def run_probes(latents: np.ndarray, values: dict[str, np.ndarray], splits: dict[str, np.ndarray],
               units: dict[str, str] | None = None, progress: bool = False, seed: int = 0,
               **mlp_kwargs) -> list[ProbeResult]:
    """Fit both probes of every property on ``splits["train"]`` (model choice on ``"val"``) and score
    them on ``"test"``.

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> y = rng.normal(size=(400, 2)); z = y @ rng.normal(size=(2, 16))
        >>> s = episode_splits(np.repeat(np.arange(40), 10))
        >>> r = run_probes(z, {"position": y}, s, epochs=20)[0]
        >>> r.linear_r2 > 0.999, r.mlp_r2 > 0.9
        (True, True)
    """
    x = np.asarray(latents, np.float64)
    tr, va, te = splits["train"], splits["val"], splits["test"]
    out = []
    for name, y in progress_bar(values.items(), desc="probing", disable=not progress, unit="property"):
        y = np.asarray(y, np.float64)
        ridge = fit_ridge(x[tr], y[tr], x[va], y[va])
        mlp = fit_mlp(x[tr], y[tr], x[va], y[va], seed=seed, **mlp_kwargs)
        lin, deep = ridge.predict(x[te]), mlp.predict(x[te])
        out.append(ProbeResult(name, (units or {}).get(name, ""), y.shape[1],
                               float(((lin - y[te]) ** 2).mean()), r2_score(y[te], lin), ridge.lam,
                               float(((deep - y[te]) ** 2).mean()), r2_score(y[te], deep), mlp.epoch))
    return out


# --------------------------------------------------------------------------------------------------
# latents, cached


def _weights_digest(ckpt, card: dict) -> str:
    if card.get("weights_sha256"):
        return card["weights_sha256"]
    p = Path(ckpt)
    card_path = p.with_suffix(".json") if p.suffix in (".json", ".safetensors") else Path(f"{p}.json")
    return hashlib.sha256(card_path.with_name(card["weights"]).read_bytes()).hexdigest()


# --------------------------------------------------------------------------------------------------
# the command


def probe(ckpt, data, out="probe", every: int = 10, seed: int = 0, batch_size: int = 64, device="cpu",
          progress: bool = True, backbone=None, trust: bool = False, **mlp_kwargs) -> dict:
    """Probe a checkpoint's latents on a dataset; write ``probe.md``, ``probe.csv``, ``probe.png`` and
    ``probe.json`` (the summary, with the weights' and dataset's hashes and the package versions).
    ``backbone`` and ``trust`` go to :func:`~torchrl_pcjepa.models.load_world_model`.

    Returns a summary: ``scene``, ``model``, ``samples`` per split, ``episodes`` per split and the
    :class:`ProbeResult` rows as dicts under ``results``.

    Examples:
        >>> s = probe("runs/reacher/model.json", "data/reacher", "runs/reacher/probe")  # doctest: +SKIP
        >>> {r["property"]: round(r["linear_r2"], 3) for r in s["results"]}              # doctest: +SKIP
    """
    from torchrl_pcjepa.data.dataset import open_dataset
    from torchrl_pcjepa.models import load_world_model

    ds = open_dataset(data)
    wm = load_world_model(ckpt, device=device, backbone=backbone, trust=trust)
    if wm.scene != ds.scene:
        raise ValueError(f"checkpoint was trained on scene {wm.scene!r}, the dataset is {ds.scene!r}")
    rows = probe_rows(ds, every)
    out = Path(out)
    key = {"checkpoint_sha256": _weights_digest(ckpt, wm.card), "dataset": str(Path(data).resolve()),
           "dataset_rows": len(ds), "every": every}
    latents = encode_rows(wm.model, ds, rows, out / "latents", key, batch_size, device, progress)
    frames = ds.frames.select("state", "target", "episode")[torch.as_tensor(rows)]
    values = property_values(ds.scene, frames["state"].numpy(), frames["target"].numpy())
    episodes = frames["episode"].numpy()
    splits = episode_splits(episodes, seed)
    units = {p.name: p.unit for p in PROPERTIES[ds.scene]}
    results = run_probes(latents, values, splits, units, progress, seed, **mlp_kwargs)
    summary = {"scene": ds.scene, "model": wm.card["model"], "checkpoint": recorded_path(ckpt),
               "data": recorded_path(data), "weights_sha256": key["checkpoint_sha256"],
               "dataset_meta_sha256": hashlib.sha256((Path(data) / "meta.json").read_bytes()).hexdigest(),
               "versions": package_versions(), "seed": seed,
               "every": every, "latent_dim": int(latents.shape[1]),
               "samples": {k: int(m.sum()) for k, m in splits.items()},
               "episodes": {k: len(np.unique(episodes[m])) for k, m in splits.items()},
               "results": [asdict(r) for r in results]}
    _write(out, summary)
    return summary


def format_probe_table(summary: dict) -> str:
    """The paper's probing table as Markdown: test MSE and R² of both probes per property."""
    s, n, e = summary, summary["samples"], summary["episodes"]
    lines = [f"{s['model']} on {s['scene']}: probes from the {s['latent_dim']}-d latent "
             f"({_short(s['checkpoint'])}), one frame in {s['every']} of each episode of {s['data']}; "
             f"train / val / test {n['train']} / {n['val']} / {n['test']} frames of "
             f"{e['train']} / {e['val']} / {e['test']} episodes", "",
             "| property | unit | dims | linear MSE | linear R² | ridge λ | MLP MSE | MLP R² |",
             "|---|---|---|---|---|---|---|---|"]
    for r in s["results"]:
        lines.append(f"| {r['property']} | {r['unit']} | {r['dims']} | {r['linear_mse']:.4g} | "
                     f"{r['linear_r2']:.3f} | {r['ridge_lambda']:.3g} | {r['mlp_mse']:.4g} | "
                     f"{r['mlp_r2']:.3f} |")
    return "\n".join(lines)


def _short(path) -> str:
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def _write(out: Path, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_pcjepa.analysis import MODEL_TITLES
    from torchrl_pcjepa.render import TITLES

    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "probe.md", lambda tmp: tmp.write_text(format_probe_table(summary) + "\n"))
    atomic_write(out / "probe.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1) + "\n"))
    res = summary["results"]

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(res[0]))
            w.writeheader()
            w.writerows(res)

    atomic_write(out / "probe.csv", write_csv)
    names = [r["property"] for r in res]
    lin = np.array([r["linear_r2"] for r in res])
    mlp = np.array([r["mlp_r2"] for r in res])
    fig, ax = plt.subplots(figsize=(max(5.5, 1.6 + 1.4 * len(res)), 4.2))
    x = np.arange(len(res))
    for off, vals, label, colour in ((-0.2, lin, "linear (ridge)", "steelblue"),
                                     (0.2, mlp, "MLP", "darkorange")):
        bars = ax.bar(x + off, np.nan_to_num(vals), 0.4, label=label, color=colour)
        ax.bar_label(bars, [f"{v:.2f}" for v in vals], fontsize=7, padding=2)
    low = min(0.0, float(np.nanmin(np.concatenate([lin, mlp]))))
    ax.set_ylim(low - 0.05, 1.3)  # headroom above R² = 1 for the bar labels and the legend
    ax.set_yticks([t for t in np.arange(-1, 1.01, 0.2) if t >= low - 0.05])
    ax.axhline(0, color="k", lw=0.6)
    ax.axhline(1, color="0.6", lw=0.6, ls="--")
    ax.set_xticks(x, [n.replace(" (", "\n(").replace(", ", ",\n") for n in names], fontsize=7)
    ax.set_ylabel("test R² (1: exact, 0: no better than the mean)", fontsize=8)
    model = MODEL_TITLES.get(summary["model"], summary["model"])
    scene = TITLES.get(summary["scene"], summary["scene"])
    ax.set_title(f"{model} on {scene}: privileged state decoded from the latent\n"
                 f"{summary['samples']['test']} test frames of {summary['episodes']['test']} held-out "
                 "episodes", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncol=2, frameon=False)
    fig.tight_layout()
    atomic_write(out / "probe.png", lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
