"""The paper's sensor-degradation sweep (Table 3): one model on the clean protocol and under range
noise and return dropout, on the observation alone and on observation and goal.

Every condition is a ``pcjepa eval`` run on the same start–goal lists, kept in its own folder under
the sweep's output (so a killed sweep resumes episode by episode), and reported as success, as a
share of the model's own clean success and as a paired difference from the clean run.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from torchrl_pcjepa.analysis.stats import check_same_lists, load_eval, paired_comparison, paired_rates
from torchrl_pcjepa.evaluate import EvalConfig, evaluate

__all__ = ["CONDITIONS", "PAPER_TABLE3", "Condition", "compare_sweeps", "degrade", "format_degrade_table",
           "paper_share", "select_conditions"]


@dataclass(frozen=True)
class Condition:
    """One sensor condition: ``kind`` names the perturbation (``clean`` for none)."""

    kind: str
    noise: float = 0.0
    dropout: float = 0.0
    scope: str = "obs"

    @property
    def slug(self) -> str:
        """The condition's folder under the sweep's output."""
        return "clean" if self.kind == "clean" else f"{self.kind.replace(' ', '').replace('%', 'pct')}-{self.scope}"

    @property
    def name(self) -> str:
        where = {"obs": "observation", "both": "observation + goal"}[self.scope]
        return "clean" if self.kind == "clean" else f"{self.kind}, {where}"


# The paper's perturbations: (name, range noise, dropout)
_PERTURBATIONS = (("noise 0.25 %", 0.0025, 0.0), ("noise 0.5 %", 0.005, 0.0),
                  ("dropout 25 %", 0.0, 0.25), ("dropout 50 %", 0.0, 0.5))
CONDITIONS = [Condition("clean"), *[Condition(kind, noise, dropout, scope) for scope in ("obs", "both")
                                    for kind, noise, dropout in _PERTURBATIONS]]


def select_conditions(slugs) -> list[Condition]:
    """The conditions whose folder names are ``slugs``, clean first and the rest in the sweep's
    order, for running part of the sweep (the rest resumes later from the same folder).

    Examples:
        >>> [c.slug for c in select_conditions(["noise0.5pct-both", "noise0.25pct-obs"])]
        ['clean', 'noise0.25pct-obs', 'noise0.5pct-both']
    """
    known = {c.slug for c in CONDITIONS}
    unknown = [s for s in slugs if s not in known]
    if unknown:
        raise ValueError(f"unknown condition(s) {', '.join(unknown)}; the sweep's are {', '.join(sorted(known))}")
    # the clean run is always kept: every other condition is reported against it
    return [c for c in CONDITIONS if c.slug in slugs or c.kind == "clean"]


# Paper Table 3: the clean success % and, per (perturbation, scope), the success as a % of it;
# obs and both list the cells in _PERTURBATIONS' order.
def _paper(clean: float, obs: tuple, both: tuple) -> dict:
    kinds = [kind for kind, _, _ in _PERTURBATIONS]
    return {"clean": clean, **{(k, "obs"): v for k, v in zip(kinds, obs)},
            **{(k, "both"): v for k, v in zip(kinds, both)}}


PAPER_TABLE3 = {
    ("tworoom", "point-lewm"): _paper(87.0, (80.2, 52.2, 99.8, 98.9), (61.6, 37.9, 96.1, 92.2)),
    ("tworoom", "point-delta-jepa"): _paper(100.0, (42.8, 36.0, 72.2, 64.0), (31.0, 35.8, 60.4, 50.2)),
    ("reacher", "point-lewm"): _paper(80.4, (96.3, 90.8, 97.5, 94.8), (91.8, 87.6, 94.8, 92.3)),
    ("reacher", "point-delta-jepa"): _paper(77.6, (89.4, 62.2, 90.7, 87.3), (84.7, 58.0, 89.1, 75.9)),
    ("pusht", "point-lewm"): _paper(83.6, (1.9, 1.2, 90.7, 49.0), (3.6, 4.5, 88.6, 27.4)),
    ("pusht", "point-delta-jepa"): _paper(70.8, (3.7, 4.0, 94.6, 52.8), (4.0, 2.5, 87.0, 35.3)),
    ("cube", "point-lewm"): _paper(66.0, (103.0, 97.6, 101.5, 99.4), (97.0, 89.7, 99.1, 101.5)),
    ("cube", "point-delta-jepa"): _paper(83.4, (99.8, 98.3, 99.3, 100.7), (93.5, 77.2, 98.8, 99.5)),
}


def paper_share(scene: str, model: str | None, kind: str, scope: str) -> float | None:
    """The paper's Table 3 cell: success under ``kind`` on ``scope`` as a % of the clean success
    (``kind="clean"``: the clean success %), or None where the paper has none.

    Examples:
        >>> paper_share("tworoom", "point-lewm", "noise 0.25 %", "obs"), paper_share("tworoom", "vox-wm", "clean", "-")
        (80.2, None)
    """
    cells = PAPER_TABLE3.get((scene, model))
    if cells is None:
        return None
    return cells["clean"] if kind == "clean" else cells.get((kind, scope))


def degrade(ckpt, data, out, cfg: EvalConfig | None = None, workers: int = 1, progress: bool = True,
            conditions=CONDITIONS, trust: bool = False, batch: int = 1) -> list[dict]:
    """Evaluate ``ckpt`` under every condition; write ``degrade.csv``, ``degrade.md`` and
    ``degrade.png`` into ``out`` and return one row per condition. ``trust`` and ``batch`` go to
    :func:`~torchrl_pcjepa.evaluate.evaluate` (cards without a matching ``card_sha256``; episodes
    planned together).

    Each row holds the mean and standard deviation of the per-seed success, the share of the clean
    success it keeps (``relative_percent``) and, for a degraded condition, the paired comparison with
    the clean run over the seeds (``diff``, ``p_ttest``; None with a single seed).

    Examples:
        >>> rows = degrade("checkpoints/cube-point-lewm-cpu.json", "data/cube", "degrade/cube")  # doctest: +SKIP
    """
    cfg = cfg or EvalConfig()
    if cfg.policy != "mpc":
        raise ValueError("a degradation sweep evaluates a world model: --policy must be mpc")
    out = Path(out)
    if not conditions or conditions[0].kind != "clean":
        raise ValueError("the first condition must be the clean run, which the others are compared with")
    runs = []
    for cond in conditions:
        runs.append(evaluate(data, replace(cfg, noise=cond.noise, dropout=cond.dropout, scope=cond.scope),
                             ckpt=ckpt, out=out / cond.slug, workers=workers, progress=progress, trust=trust,
                             batch=batch))
    from torchrl_pcjepa.models import world_model_kind

    model = world_model_kind(ckpt)
    clean = runs[0]
    rows = []
    for cond, run in zip(conditions, runs):
        row = {"condition": cond.name, "kind": cond.kind, "noise": cond.noise, "dropout": cond.dropout,
               "scope": "-" if cond.kind == "clean" else cond.scope,
               "mean": run["mean"], "sd": run["sd"], "per_seed": run["per_seed"],
               "relative_percent": 100 * run["mean"] / clean["mean"] if clean["mean"] > 0 else float("nan"),
               "diff": None, "p_ttest": None,
               "paper": paper_share(clean["scene"], model, cond.kind, "-" if cond.kind == "clean" else cond.scope)}
        if cond.kind != "clean" and len(run["per_seed"]) > 1:
            r = paired_comparison(run["per_seed"], clean["per_seed"])
            row.update(diff=r.diff, p_ttest=r.p_ttest)
        rows.append(row)
    summary = {"scene": clean["scene"], "checkpoint": str(ckpt), "model": model, "seeds": clean["seeds"],
               "episodes": cfg.episodes, "rows": rows}
    _write(out, summary)
    return rows


def compare_sweeps(a, b, margin: float = 10.0) -> str:
    """Two models' sweeps (``pcjepa degrade`` folders) on the same lists, condition by condition:
    each model's success as a per-seed share of its own clean success, and the paired comparison of
    those shares over the seeds, the paper's reading of which model "holds up better". Conditions
    finished in only one folder are left out; the result is a Markdown table.

    Examples:
        >>> print(compare_sweeps("docs/evals/tworoom-lewm-degrade-10x50",
        ...                      "docs/evals/tworoom-pdj-degrade-10x50"))  # doctest: +SKIP
    """
    a, b = Path(a), Path(b)
    clean_a, clean_b = load_eval(a / "clean"), load_eval(b / "clean")
    check_same_lists(clean_a, clean_b)
    ca, cb = (np.asarray(x, np.float64) for x in paired_rates(clean_a, clean_b))
    if (ca == 0).any() or (cb == 0).any():
        raise ValueError(f"a seed with no clean success has no share of it: {a / 'clean'} per seed {ca.tolist()}, "
                         f"{b / 'clean'} per seed {cb.tolist()}")
    scene, models = clean_a["scene"], [_sweep_model(f, r) for f, r in ((a, clean_a), (b, clean_b))]
    lines = [f"A: {a} ({models[0]}), clean {ca.mean():.1f} %", f"B: {b} ({models[1]}), clean {cb.mean():.1f} %",
             f"paired over {len(ca)} seeds × {clean_a['config'].get('episodes')} episodes ({scene}); share: "
             "success as % of the model's own clean success, seed by seed", "",
             f"| condition | A success % | B success % | A share | B share | Δ share (A − B) [95 % CI] | paired p "
             f"| TOST p (±{margin:g}) | paper: A / B share |", "|---|---|---|---|---|---|---|---|---|"]
    compared = 0
    for cond in CONDITIONS[1:]:
        if not all((f / cond.slug / "results.json").exists() for f in (a, b)):
            continue
        ra, rb = load_eval(a / cond.slug), load_eval(b / cond.slug)
        check_same_lists(ra, clean_a)
        check_same_lists(rb, clean_a)
        sa = 100 * np.asarray(paired_rates(clean_a, ra)[1]) / ca
        sb = 100 * np.asarray(paired_rates(clean_a, rb)[1]) / cb
        r = paired_comparison(sa, sb, margin=margin)
        paper = [paper_share(scene, m, cond.kind, cond.scope) for m in models]
        theirs = " / ".join("—" if c is None else f"{c:.1f}" for c in paper)
        lines.append(f"| {cond.name} | {ra['mean']:.1f} | {rb['mean']:.1f} | {sa.mean():.1f} | {sb.mean():.1f} | "
                     f"{r.diff:+.1f} [{r.ci95[0]:+.1f}, {r.ci95[1]:+.1f}] | {_p(r.p_ttest)} | {_p(r.p_tost)} | {theirs} |")
        compared += 1
    if not compared:
        raise ValueError(f"no degraded condition has finished in both {a} and {b}")
    return "\n".join(lines)


def _sweep_model(folder: Path, clean: dict) -> str | None:
    """The world-model kind a sweep evaluated: its ``degrade.json``'s, else its card's."""
    if (folder / "degrade.json").exists():
        return json.loads((folder / "degrade.json").read_text()).get("model")
    from torchrl_pcjepa.models import world_model_kind

    try:
        return world_model_kind(clean["checkpoint"]) if clean.get("checkpoint") else None
    except (OSError, ValueError):  # the card is not on this machine: no paper column
        return None


def _p(p: float) -> str:
    return "—" if p != p else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def format_degrade_table(summary: dict) -> str:
    """The sweep as a Markdown table like the paper's Table 3."""
    lines = [f"{summary['scene']}: {Path(summary['checkpoint']).name}, {len(summary['seeds'])} seeds × "
             f"{summary['episodes']} episodes on the same start-goal lists", "",
             "| condition | success % | share of clean | Δ vs clean (paired p) | paper: share of clean |",
             "|---|---|---|---|---|"]
    for r in summary["rows"]:
        if r["diff"] is None:
            vs = ""
        elif np.isnan(r["p_ttest"]):
            vs = f"{r['diff']:+.1f} (the same on every seed)"
        else:
            p = "p < 0.001" if r["p_ttest"] < 0.001 else f"p = {r['p_ttest']:.3f}"
            vs = f"{r['diff']:+.1f} ({p})"
        paper = r.get("paper")
        if paper is None:
            paper = "—"
        elif r["kind"] == "clean":
            paper = f"clean {paper:.1f} %"
        else:
            paper = f"{paper:.1f} %"
        lines.append(f"| {r['condition']} | {r['mean']:.1f} ± {r['sd']:.1f} | {r['relative_percent']:.0f} % | {vs} "
                     f"| {paper} |")
    return "\n".join(lines)


def _write(out: Path, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "degrade.json").write_text(json.dumps(summary, indent=1))
    (out / "degrade.md").write_text(format_degrade_table(summary) + "\n")
    with open(out / "degrade.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["condition", "noise", "dropout", "scope", "success_mean", "success_sd",
                    "relative_to_clean_percent", "diff_vs_clean", "p_ttest_vs_clean", "paper_percent"])
        for r in summary["rows"]:
            w.writerow([r["condition"], r["noise"], r["dropout"], r["scope"], f"{r['mean']:.2f}", f"{r['sd']:.2f}",
                        f"{r['relative_percent']:.1f}", "" if r["diff"] is None else f"{r['diff']:.2f}",
                        "" if r["p_ttest"] is None else f"{r['p_ttest']:.4f}",
                        "" if r.get("paper") is None else r["paper"]])
    from torchrl_pcjepa.analysis import MODEL_TITLES
    from torchrl_pcjepa.render import TITLES

    rows = summary["rows"]
    clean, rest = rows[0], rows[1:]
    labels = list(dict.fromkeys(r["kind"] for r in rest))
    fig, ax = plt.subplots(figsize=(7.5, 3.9))
    x = np.arange(len(labels))
    scale = 100 / clean["mean"] if clean["mean"] > 0 else np.nan
    shown_paper = False
    for i, (scope, colour, where) in enumerate((("obs", "tab:blue", "observation only"),
                                                ("both", "tab:orange", "observation + goal"))):
        cells = [next((r for r in rest if r["scope"] == scope and r["kind"] == kind), None) for kind in labels]
        shares = [np.nan if c is None else c["relative_percent"] for c in cells]
        sds = [0 if c is None else c["sd"] * scale for c in cells]
        at = x + (i - 0.5) * 0.38
        ax.bar(at, shares, 0.38, yerr=sds, capsize=3, color=colour, label=f"ours, {where}")
        paper = [np.nan if c is None or c.get("paper") is None else c["paper"] for c in cells]
        if not np.isnan(paper).all():
            ax.scatter(at, paper, marker="D", s=28, color="k", zorder=3,
                       label=None if shown_paper else "paper's Table 3")
            shown_paper = True
    ax.axhline(100, color="k", ls="--", lw=1, label="clean (100 %)")
    ax.set_xticks(x, labels)
    ax.set_ylim(0, max(110, np.nanmax([r["relative_percent"] for r in rest] + [100]) + 15))
    ax.set_ylabel("success as % of clean success\n(bars: mean ± sd over seeds)")
    paper_clean = clean.get("paper")
    model = MODEL_TITLES.get(summary.get("model"), summary.get("model") or "model")
    ax.set_title(f"{model} on {TITLES.get(summary['scene'], summary['scene'])} under sensor degradation, "
                 f"{len(summary['seeds'])} seeds × {summary['episodes']} episodes\nclean success: ours "
                 f"{clean['mean']:.1f} %" + ("" if paper_clean is None else f", paper {paper_clean:.1f} %"),
                 fontsize=9)
    # below the axes: inside, it would hide the paper's markers near 100 %
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=4, frameon=False)
    fig.tight_layout()
    fig.savefig(out / "degrade.png", dpi=110)
    plt.close(fig)
