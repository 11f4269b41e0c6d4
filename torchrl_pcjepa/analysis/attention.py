"""Where the encoder looks (paper Appendix D, Figure 5): CLS attention rollout mapped onto the scan.

Attention rollout (Abnar & Zuidema, 2020) follows the CLS token's attention down the trunk: each
block's weights are averaged over heads, the identity is added for the residual path and the rows
are renormalised, and the blocks' matrices are multiplied from the last down to the first. The CLS
row of the product says how much of the final CLS state flows from each input token; dropping the
learned CLS input itself and renormalising gives one weight per token.

A token summarises the points inside its metric ball (the tokenizer reads a uniform draw of them),
so each point receives the summed weight of the tokens whose balls contain it, and the map is
normalised to sum to 1 per cloud. A point keeps the full weight of every ball it lies in rather than
a share of it, so dense floor balls and the few points of a thin entity compare fairly. Points in no
ball get 0 (and are drawn grey).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa.analysis import MODEL_TITLES
from torchrl_pcjepa.models.grouping import ball_query, farthest_point_sample, pack_valid
from torchrl_pcjepa.sensor import SENTINEL

__all__ = ["attention_rollout", "token_cover", "points_attention", "cls_attention_map",
           "save_attention_png", "attention_figure"]


def attention_rollout(weights: torch.Tensor) -> torch.Tensor:
    """Token weights ``(B, K)`` float64 (rows sum to 1) from attention ``(B, depth, heads, 1+K, 1+K)``.

    Examples:
        >>> w = torch.softmax(torch.randn(2, 3, 4, 6, 6), -1)
        >>> r = attention_rollout(w)
        >>> r.shape, r.sum(-1).round(decimals=6).tolist()
        (torch.Size([2, 5]), [1.0, 1.0])
    """
    if weights.dim() != 5 or weights.shape[-1] != weights.shape[-2]:
        raise ValueError(f"expected attention weights (B, depth, heads, T, T), got {tuple(weights.shape)}")
    a = weights.double().mean(2)
    eye = torch.eye(a.shape[-1], dtype=a.dtype)
    a = a + eye
    a = a / a.sum(-1, keepdim=True)
    r = eye.expand_as(a[:, 0])
    for layer in range(a.shape[1]):
        r = a[:, layer] @ r
    cls = r[:, 0, 1:]
    return cls / cls.sum(-1, keepdim=True)


def token_cover(clouds: torch.Tensor, tokens: int, radius: float) -> np.ndarray:
    """``(B, K, M)`` indices into each cloud's rays of the points inside each token's ball.

    The encoder's FPS centres and its ball-membership rule (:func:`ball_query`), asked for as many
    neighbours as the largest cloud has points, so that every point of a ball is returned; smaller
    balls repeat their points cyclically.

    Examples:
        >>> cloud = torch.tensor([[0., 0., 0.], [-1., -1., -1.], [0.01, 0., 0.], [5., 0., 0.]])
        >>> cover = token_cover(cloud[None], tokens=2, radius=0.1)
        >>> [sorted(set(c)) for c in cover[0].tolist()]
        [[0, 2], [3]]
    """
    points, lengths = pack_valid(clouds)
    centres = farthest_point_sample(points, lengths, tokens)
    nbr = ball_query(points, lengths, centres, radius, int(lengths.max())).numpy()
    valid = (clouds.detach().cpu().numpy() != SENTINEL).any(-1)
    # pack_valid keeps the valid points in ray order, so packed index i is the i-th valid ray
    return np.stack([np.flatnonzero(valid[b])[nbr[b]] for b in range(len(nbr))])


def points_attention(token_weights: np.ndarray, cover: np.ndarray, num_points: int) -> np.ndarray:
    """``(B, N)`` per-point attention: the summed weight of the tokens whose balls hold each point,
    per cloud normalised to sum to 1 (a point listed twice for one ball counts once).

    Examples:
        >>> cover = np.array([[[0, 2], [2, 2]]])  # token 0 holds points 0 and 2, token 1 point 2
        >>> points_attention(np.array([[0.75, 0.25]]), cover, 4).round(4).tolist()
        [[0.4286, 0.0, 0.5714, 0.0]]
    """
    w = np.asarray(token_weights, np.float64)
    out = np.zeros((len(w), num_points))
    for b in range(len(w)):
        inside = np.zeros((w.shape[1], num_points), bool)
        inside[np.arange(w.shape[1])[:, None], cover[b]] = True
        out[b] = w[b] @ inside
    return out / out.sum(1, keepdims=True)


def cls_attention_map(model, clouds: torch.Tensor) -> dict[str, np.ndarray]:
    """CLS attention rollout of a :class:`~torchrl_pcjepa.models.PointJEPA` (eval mode) on clouds.

    Returns ``points (B, N)`` (per-point attention, sums to 1 per cloud), ``tokens (B, K)`` (the
    rollout's token weights) and ``cover (B, K, M)`` (the rays inside each token's ball).

    Examples:
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> cloud = torch.rand(1, 600, 3) * torch.tensor([2.0, 2.0, 0.3]) + torch.tensor([3.0, -1.0, -0.5])
        >>> m = cls_attention_map(jepa, cloud)
        >>> m["points"].shape, round(float(m["points"].sum()), 6)
        ((1, 600), 1.0)
    """
    enc = model.encoder
    if clouds.dim() == 2:
        clouds = clouds.unsqueeze(0)
    _, weights = enc.attention_weights(clouds)
    tokens = attention_rollout(weights).numpy()
    c = enc.cfg
    cover = token_cover(clouds, c.tokens, c.radius)
    return {"points": points_attention(tokens, cover, clouds.shape[-2]), "tokens": tokens, "cover": cover}


def save_attention_png(path, attention: np.ndarray, cloud: np.ndarray, sensor, rgb: np.ndarray | None,
                       moving: np.ndarray, ground: np.ndarray, title: str) -> None:
    """Simulator view | scan coloured by attention | the same attention in the sensor's own image.

    Args:
        attention: ``(N,)`` per-ray attention summing to 1; ``cloud`` the ``(N, 3)`` sensor-frame scan.
        sensor: the :class:`~torchrl_pcjepa.sensor.RangeSensor` that cast it (pose and image size).
        rgb: the simulator's picture, or None where there is none (no OpenGL).
        moving, ground: ``(N,)`` whether each ray hit a moving entity, the ground.
        title: the figure's first title line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    valid = ~(cloud == SENTINEL).all(-1)
    inside = attention > 0
    vmax = float(attention.max())
    # log scale: per-point values span orders of magnitude between a hot entity and the floor
    norm = LogNorm(vmin=max(float(attention[inside].min()), vmax * 1e-3), vmax=vmax)
    fig = plt.figure(figsize=(15, 5.4))
    grid = fig.add_gridspec(1, 4, width_ratios=[1, 1.25, 1, 0.05], wspace=0.15)
    ax = fig.add_subplot(grid[0])
    if rgb is not None:
        ax.imshow(rgb)
        ax.set_title("simulator view", fontsize=9)
    else:
        ax.text(0.5, 0.5, "no simulator view:\nthis machine has no OpenGL library\n(e.g. apt-get install "
                "libosmesa6)", ha="center", va="center", fontsize=9, transform=ax.transAxes)
    ax.axis("off")

    ax3 = fig.add_subplot(grid[1], projection="3d")
    pts = sensor.sensor_to_world(cloud.astype(np.float64))
    keep = valid.copy()
    things = valid & ~ground
    if things.sum() > 10:  # crop far floor away, as the scan pictures do, so the entities stay visible
        lo, hi = pts[things].min(0), pts[things].max(0)
        half = 0.6 * (hi - lo)[:2].max() + 0.05
        keep &= (np.abs(pts[:, :2] - (lo + hi)[:2] / 2) <= half).all(1)
    grey = keep & ~inside
    ax3.scatter(*pts[grey].T, c="0.82", s=1, linewidths=0)
    hot = np.flatnonzero(keep & inside)
    hot = hot[np.argsort(attention[hot])]  # the hottest points are drawn last, on top
    sc = ax3.scatter(*pts[hot].T, c=attention[hot], cmap="inferno", norm=norm,
                     s=np.where(moving[hot], 9.0, 3.0), linewidths=0)
    lo, hi = pts[keep].min(0), pts[keep].max(0)
    ax3.set_box_aspect(np.maximum(hi - lo, 0.33 * (hi - lo).max()))
    ax3.view_init(elev=35, azim=float(np.degrees(np.arctan2(sensor.origin[1], sensor.origin[0]))) + 30)
    ax3.set_xlabel("x (m)", fontsize=8)
    ax3.set_ylabel("y (m)", fontsize=8)
    ax3.set_zlabel("z (m)", fontsize=8)
    ax3.tick_params(labelsize=7)
    ax3.set_title(f"range scan in the world, cropped to the entities\n({int(valid.sum())} returns; grey: "
                  "in no token's ball)", fontsize=9)

    ax2 = fig.add_subplot(grid[2])
    background = np.where(valid, 0.82, 1.0).reshape(sensor.height, sensor.width)
    ax2.imshow(background, cmap="gray", vmin=0, vmax=1)
    ax2.imshow(np.where(inside, attention, np.nan).reshape(sensor.height, sensor.width), cmap="inferno",
               norm=norm)
    ax2.set_title("the same, as the sensor sees it: one pixel per ray\n(white: misses; grey: in no "
                  "token's ball)", fontsize=9)
    ax2.set_xticks([])
    ax2.set_yticks([])
    fig.colorbar(sc, cax=fig.add_subplot(grid[3]), label="attention per point, log scale\n(sums to 1 over "
                 f"the scan; uniform: 1/{int(valid.sum())} = {1 / valid.sum():.1e})")
    fig.suptitle(f"{title}\n{100 * attention[moving].sum():.1f} % of the attention lies on the moving "
                 f"entities, which make up {100 * moving[valid].mean():.1f} % of the returns; warmer = "
                 "more attention", fontsize=10, y=1.04)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _load_point_model(ckpt, trust: bool):
    from torchrl_pcjepa.models import PointJEPA, load_world_model, world_model_kind
    from torchrl_pcjepa.models.token_wm import TOKEN_KINDS

    kind = world_model_kind(ckpt)
    if kind in TOKEN_KINDS:  # refused before loading: a frozen-wm card would need its backbone
        raise ValueError(f"{ckpt} is a {kind} model: the attention rollout reads a point encoder's CLS "
                         "attention, and a token model has no encoder to attend")
    wm = load_world_model(ckpt, trust=trust)
    if not isinstance(wm.model, PointJEPA):
        raise ValueError(f"{ckpt} is not a point model: the attention rollout reads a point encoder's CLS attention")
    return wm


def _scan_attention(wm, e) -> dict:
    """Reset ``e``, scan its start state and map the model's CLS attention onto the scan."""
    e.reset()
    state = e.scene.get_state()
    hit = e.sensor.cast(e.scene.pose(state))
    cloud = e.sensor.to_points(hit.dist)
    moving = (hit.geom >= 0) & e.sensor.moving[np.maximum(hit.geom, 0)]
    att = cls_attention_map(wm.model, torch.from_numpy(cloud))["points"][0]
    valid = hit.dist >= 0
    return {"state": state, "cloud": cloud, "moving": moving, "attention": att,
            "ground": np.isin(hit.geom, e.scene.ground_geoms),
            "moving_attention": float(att[moving].sum()), "moving_returns": float(moving[valid].mean()),
            "covered_returns": float((att > 0)[valid].mean())}


_SHARES = ("moving_attention", "moving_returns", "covered_returns")


def attention_figure(ckpt, out, env: str | None = None, seed: int = 0, trust: bool = False,
                     starts: int = 1) -> dict:
    """Map the model's CLS attention rollout onto start scans of ``env`` (default: the checkpoint's
    scene) and draw the first to ``out``; returns the shares on moving entities.

    The start states are the resets with env seeds ``seed`` .. ``seed + starts - 1``. The returned
    ``moving_attention`` (the attention's share on the moving entities), ``moving_returns`` (their
    share of the returns) and ``covered_returns`` (the share of returns in some token's ball) are
    means over the starts; ``per_start`` lists each start's, with its seed and simulator state. With ``starts > 1`` the summary is also
    written beside the picture (``out`` with a ``.json`` suffix, with the card's hashes and the
    package versions). Only a point model has a CLS token: a token model's card is refused.
    ``trust`` goes to :func:`~torchrl_pcjepa.models.load_world_model`.

    Examples:
        >>> s = attention_figure("checkpoints/tworoom-point-lewm-cpu.json", "attn.png", starts=20)  # doctest: +SKIP
        >>> s["moving_attention"] > s["moving_returns"]  # doctest: +SKIP
        True
    """
    import json

    from torchrl_pcjepa.atomic import atomic_write
    from torchrl_pcjepa.env import make_env
    from torchrl_pcjepa.render import TITLES
    from torchrl_pcjepa.versions import package_versions

    if starts < 1:
        raise ValueError(f"starts is the number of start states to scan, at least 1, got {starts}")
    wm = _load_point_model(ckpt, trust)
    e = make_env(env or wm.scene, seed=seed)
    wm.check_env(e)
    per_start = []
    for k in range(starts):
        if k:
            e.set_seed(seed + k)
        m = _scan_attention(wm, e)
        if not k:
            title = (f"{MODEL_TITLES.get(wm.card['model'], wm.card['model'])} on "
                     f"{TITLES.get(e.scene.name, e.scene.name)}: CLS attention rollout ({Path(ckpt).name}, "
                     f"env seed {seed})")
            save_attention_png(out, m["attention"], m["cloud"], e.sensor, e.scene.render(m["state"]),
                               m["moving"], m["ground"], title)
        per_start.append({"seed": seed + k, "state": m["state"].tolist(), **{key: m[key] for key in _SHARES}})
    summary = {"scene": e.scene.name, "checkpoint": str(ckpt), "model": wm.card["model"],
               **{key: float(np.mean([r[key] for r in per_start])) for key in _SHARES},
               "starts": starts, "per_start": per_start}
    if starts > 1:
        summary.update(weights_sha256=wm.card.get("weights_sha256"), card_sha256=wm.card.get("card_sha256"),
                       versions=package_versions())
        atomic_write(Path(out).with_suffix(".json"),
                     lambda tmp: tmp.write_text(json.dumps(summary, indent=1) + "\n"))
    return summary
