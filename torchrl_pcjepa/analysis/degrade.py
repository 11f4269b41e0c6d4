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

from torchrl_pcjepa.analysis.stats import paired_comparison
from torchrl_pcjepa.evaluate import EvalConfig, evaluate

__all__ = ["CONDITIONS", "Condition", "degrade", "format_degrade_table"]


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


CONDITIONS = [Condition("clean"), *[
    Condition(kind, noise, dropout, scope) for scope in ("obs", "both")
    for kind, noise, dropout in (("noise 0.25 %", 0.0025, 0.0), ("noise 0.5 %", 0.005, 0.0),
                                 ("dropout 25 %", 0.0, 0.25), ("dropout 50 %", 0.0, 0.5))]]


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
    clean = runs[0]
    rows = []
    for cond, run in zip(conditions, runs):
        row = {"condition": cond.name, "kind": cond.kind, "noise": cond.noise, "dropout": cond.dropout,
               "scope": "-" if cond.kind == "clean" else cond.scope,
               "mean": run["mean"], "sd": run["sd"], "per_seed": run["per_seed"],
               "relative_percent": 100 * run["mean"] / clean["mean"] if clean["mean"] > 0 else float("nan"),
               "diff": None, "p_ttest": None}
        if cond.kind != "clean" and len(run["per_seed"]) > 1:
            r = paired_comparison(run["per_seed"], clean["per_seed"])
            row.update(diff=r.diff, p_ttest=r.p_ttest)
        rows.append(row)
    summary = {"scene": clean["scene"], "checkpoint": str(ckpt), "seeds": clean["seeds"],
               "episodes": cfg.episodes, "rows": rows}
    _write(out, summary)
    return rows


def format_degrade_table(summary: dict) -> str:
    """The sweep as a Markdown table like the paper's Table 3."""
    lines = [f"{summary['scene']}: {Path(summary['checkpoint']).name}, {len(summary['seeds'])} seeds × "
             f"{summary['episodes']} episodes on the same start-goal lists", "",
             "| condition | success % | share of clean | Δ vs clean (paired p) |", "|---|---|---|---|"]
    for r in summary["rows"]:
        if r["diff"] is None:
            vs = ""
        elif np.isnan(r["p_ttest"]):
            vs = f"{r['diff']:+.1f} (the same on every seed)"
        else:
            vs = f"{r['diff']:+.1f} (p = {r['p_ttest']:.3f})"
        lines.append(f"| {r['condition']} | {r['mean']:.1f} ± {r['sd']:.1f} | {r['relative_percent']:.0f} % | {vs} |")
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
                    "relative_to_clean_percent", "diff_vs_clean", "p_ttest_vs_clean"])
        for r in summary["rows"]:
            w.writerow([r["condition"], r["noise"], r["dropout"], r["scope"], f"{r['mean']:.2f}", f"{r['sd']:.2f}",
                        f"{r['relative_percent']:.1f}", "" if r["diff"] is None else f"{r['diff']:.2f}",
                        "" if r["p_ttest"] is None else f"{r['p_ttest']:.4f}"])
    rows = summary["rows"]
    clean, rest = rows[0], rows[1:]
    labels = list(dict.fromkeys(r["kind"] for r in rest))
    fig, ax = plt.subplots(figsize=(7, 3.6))
    x = np.arange(len(labels))
    for i, (scope, colour, where) in enumerate((("obs", "tab:blue", "observation only"),
                                                ("both", "tab:orange", "observation + goal"))):
        cells = [next((r for r in rest if r["scope"] == scope and r["kind"] == kind), None) for kind in labels]
        means = [np.nan if c is None else c["mean"] for c in cells]
        sds = [0 if c is None else c["sd"] for c in cells]
        ax.bar(x + (i - 0.5) * 0.38, means, 0.38, yerr=sds, capsize=3, color=colour, label=where)
    ax.axhline(clean["mean"], color="k", ls="--", label=f"clean {clean['mean']:.1f} %")
    ax.set_xticks(x, labels)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success % (mean ± sd over seeds)")
    ax.set_title(f"{summary['scene']}: planning success under sensor degradation "
                 f"({len(summary['seeds'])} seeds × {summary['episodes']} episodes)", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "degrade.png", dpi=110)
    plt.close(fig)
