"""Paired statistics over per-seed success rates (paper Appendix E, Table 8).

Each evaluation seed fixes the same start–goal pairs for every model, so two ``pcjepa eval`` runs on
the same lists are compared seed by seed: the per-seed differences ``d = a − b`` (in points) carry
the comparison, and the seed-to-seed spread in episode difficulty cancels.

- the paired two-sided *t*-test asks whether the data show any difference at all;
- the paired TOST (two one-sided tests) asks whether they rule out a difference larger than a margin
  in either direction: ``H0: |Δ| ≥ margin``, rejected when both one-sided tests reject, so its
  *p* is the larger of the two one-sided *p* values;
- the 95 % interval of the mean difference is ``mean ± t_{0.975, n−1} · sd / √n``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import stats

__all__ = ["PairedComparison", "paired_comparison", "load_eval", "check_same_lists", "paired_rates",
           "format_comparison", "save_comparison_png", "comparison_figure"]


@dataclass(frozen=True)
class PairedComparison:
    """The paired comparison of two sets of per-seed success rates (``a − b``, in points)."""

    n: int
    mean_a: float
    mean_b: float
    diff: float
    sd: float
    ci95: tuple[float, float]
    t: float
    p_ttest: float
    margin: float
    p_tost: float

    @property
    def df(self) -> int:
        return self.n - 1

    def to_dict(self) -> dict:
        return {**asdict(self), "ci95": list(self.ci95), "df": self.df}


def paired_comparison(a, b, margin: float = 10.0) -> PairedComparison:
    """Paired t-test, paired TOST at ``±margin`` and the 95 % interval of ``mean(a − b)``.

    When the differences do not vary from seed to seed the t statistics are infinite (or, for
    identical inputs, undefined) as in :func:`scipy.stats.ttest_rel`; the TOST then rests on the
    sign of ``margin − |Δ|``.

    Args:
        a, b: per-seed success rates in percent, paired by position.
        margin: equivalence margin in points (positive).

    Examples:
        >>> r = paired_comparison([80, 84, 90, 76, 86], [78, 85, 86, 75, 80], margin=10)
        >>> round(r.diff, 1), round(r.p_ttest, 3), round(r.p_tost, 4)
        (2.4, 0.118, 0.0016)
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two equally long lists of per-seed rates, got shapes {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError(f"a paired test needs at least 2 seeds, got {len(a)}")
    if not margin > 0:
        raise ValueError(f"the equivalence margin must be positive, got {margin}")
    d = a - b
    n, mean, sd = len(d), float(d.mean()), float(d.std(ddof=1))
    se, df = sd / math.sqrt(n), n - 1
    half = float(stats.t.ppf(0.975, df)) * se
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.float64(mean) / se
        t_low = np.float64(mean + margin) / se  # H0: Δ ≤ −margin, rejected for large t_low
        t_high = np.float64(mean - margin) / se  # H0: Δ ≥ +margin, rejected for small t_high
    p = float(2 * stats.t.sf(abs(t), df)) if not np.isnan(t) else math.nan
    p_tost = max(float(stats.t.sf(t_low, df)), float(stats.t.cdf(t_high, df)))
    return PairedComparison(n, float(a.mean()), float(b.mean()), mean, sd, (mean - half, mean + half),
                            float(t), p, float(margin), p_tost)


# --------------------------------------------------------------------------------------------------
# pcjepa eval outputs


def load_eval(path) -> dict:
    """Read a ``pcjepa eval`` output (its folder or its ``results.json``) with the dataset it used.

    The dataset comes from ``results.json`` when it names one, else from the first line of the
    ``episodes.jsonl`` journal beside it (None when neither says).
    """
    p = Path(path)
    file = p / "results.json" if p.is_dir() else p
    if not file.exists():
        raise FileNotFoundError(f"{path}: no pcjepa eval results (expected {file})")
    try:
        res = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{file} is not a pcjepa eval results.json: {err}") from None
    missing = [k for k in ("scene", "seeds", "per_seed", "config")
               if not isinstance(res, dict) or k not in res]
    if missing:
        raise ValueError(f"{file} is not a pcjepa eval results.json: it lacks {', '.join(missing)}")
    if not isinstance(res["seeds"], list) or not isinstance(res["per_seed"], list):
        raise ValueError(f"{file}: 'seeds' and 'per_seed' must be lists")
    if len(res["seeds"]) != len(res["per_seed"]):
        raise ValueError(f"{file} has {len(res['seeds'])} seeds but {len(res['per_seed'])} per-seed rates")
    for seed, rate in zip(res["seeds"], res["per_seed"]):
        if not (isinstance(rate, (int, float)) and not isinstance(rate, bool) and 0 <= rate <= 100):
            raise ValueError(f"{file}: the success rate of seed {seed} is {rate!r}, not a percentage in [0, 100]")
    if not isinstance(res["config"], dict):
        raise ValueError(f"{file}: 'config' must be an object")
    data = res.get("data")
    journal = file.with_name("episodes.jsonl")
    if data is None and journal.exists():
        with open(journal) as f:
            data = json.loads(f.readline()).get("data")
    return {**res, "data": data, "path": str(file)}


def check_same_lists(a: dict, b: dict) -> None:
    """Refuse two evaluations whose start–goal lists differ, naming every setting that differs.

    The lists are fixed by the scene, the dataset, the seeds, the episodes per seed and the goal
    offset; outputs that record the content hash of each seed's task list
    (``tasks_sha256_per_seed``) are compared by it, whatever the order of their seeds, and so are
    outputs that record the hash of the whole list (``identity.tasks_sha256``) and ran their seeds in
    the same order, so a dataset re-collected under the same path is caught; for older outputs the
    share of pairs already solved at the start serves as a fingerprint of the lists.
    """
    per_seed = all(isinstance(r.get("tasks_sha256_per_seed"), dict) for r in (a, b))
    same_order = list(a["seeds"]) == list(b["seeds"])

    def tasks(r):
        if per_seed:
            return r["tasks_sha256_per_seed"]
        # The whole list's hash follows the seeds' order: it tells only outputs of one order apart.
        return (r.get("identity") or {}).get("tasks_sha256") if same_order else None

    def settings(r):
        c = r["config"]
        return {"scene": r["scene"], "seeds": sorted(r["seeds"]), "episodes per seed": c.get("episodes"),
                "goal offset": c.get("goal_offset"), "dataset": r["data"],
                "share of pairs solved at the start": r.get("solved_at_start_percent"),
                "task list (SHA-256)": tasks(r)}

    sa, sb = settings(a), settings(b)
    unknown = ("dataset", "share of pairs solved at the start", "task list (SHA-256)")  # older outputs lack them
    if None not in (sa["task list (SHA-256)"], sb["task list (SHA-256)"]):
        del sa["dataset"], sb["dataset"]  # the lists' content decides; a path names one machine's folder
    diff = [f"{k}: {sa[k]} vs {sb[k]}" for k in sa
            if sa[k] != sb[k] and not (k in unknown and None in (sa[k], sb[k]))]
    if diff:
        raise ValueError(f"{a['path']} and {b['path']} were evaluated on different start-goal lists, "
                         f"so they cannot be paired; differing: {'; '.join(diff)}")


def paired_rates(a: dict, b: dict) -> tuple[list[float], list[float]]:
    """Both evaluations' per-seed success rates in the seed order of ``a`` (after
    :func:`check_same_lists`, both hold the same seeds)."""
    rb = dict(zip(b["seeds"], b["per_seed"]))
    return list(a["per_seed"]), [rb[s] for s in a["seeds"]]


def _label(r: dict) -> str:
    c = r["config"]
    ckpt = Path(r.get("checkpoint") or "?")
    who = "random" if c.get("policy") == "random" else f"{ckpt.parent.name}/{ckpt.name}"
    how = "" if c.get("policy") == "random" else f", planner {c.get('planner')}"
    return f"{Path(r['path']).parent.name} ({who}{how})"


def _p(p: float) -> str:
    if math.isnan(p):
        return "undefined"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _p_is(p: float) -> str:
    """``p < 0.001`` or ``p = 0.037``, for sentences."""
    return f"p {_p(p)}" if p < 0.001 else f"p = {_p(p)}"


def format_comparison(a: dict, b: dict, r: PairedComparison) -> str:
    """The comparison as a short Markdown report: who, the table, and what it means at 5 %."""
    per_a, per_b = dict(zip(a["seeds"], a["per_seed"])), dict(zip(b["seeds"], b["per_seed"]))
    lines = [f"A: {_label(a)}: {r.mean_a:.1f} % success", f"B: {_label(b)}: {r.mean_b:.1f} % success",
             f"paired over {r.n} seeds × {a['config'].get('episodes')} episodes ({a['scene']})", "",
             f"| Δ (A − B) | 95 % CI | paired t | paired t p | TOST p (±{r.margin:g}) |",
             "|---|---|---|---|---|",
             f"| {r.diff:+.1f} | [{r.ci95[0]:+.1f}, {r.ci95[1]:+.1f}] | t({r.df}) = {r.t:.2f} | "
             f"{_p(r.p_ttest)} | {_p(r.p_tost)} |", ""]
    if math.isnan(r.p_ttest):
        lines.append("A and B succeed equally on every seed: no difference to test.")
    elif r.p_ttest < 0.05:
        lines.append(f"A and B differ at the 5 % level ({_p_is(r.p_ttest)}): A is {abs(r.diff):.1f} "
                     f"points {'better' if r.diff > 0 else 'worse'}.")
    else:
        lines.append(f"No difference detected at the 5 % level ({_p_is(r.p_ttest)}); that alone is not "
                     "evidence of parity.")
    if r.p_tost < 0.05:
        lines.append(f"Equivalent within ±{r.margin:g} points at the 5 % level (TOST {_p_is(r.p_tost)}).")
    else:
        lines.append(f"Equivalence within ±{r.margin:g} points is not established at the 5 % level (TOST "
                     f"{_p_is(r.p_tost)}).")
    lines.append("per-seed success % (A / B): " + ", ".join(
        f"{s}: {per_a[s]:.0f}/{per_b[s]:.0f}" for s in sorted(per_a)))
    return "\n".join(lines)


def save_comparison_png(a: dict, b: dict, r: PairedComparison, path) -> None:
    """Both evaluations' success per seed side by side, their means, and the paired result."""
    import matplotlib.pyplot as plt

    fig = comparison_figure(a, b, r)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def comparison_figure(a: dict, b: dict, r: PairedComparison):
    """The figure :func:`save_comparison_png` writes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(a["seeds"])
    per_b = dict(zip(b["seeds"], b["per_seed"]))
    x = np.arange(len(seeds))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.6 * len(seeds) + 2.5), 4.2))
    for i, (label, rates, mean, colour) in enumerate((
            (f"A: {_label(a)}", a["per_seed"], r.mean_a, "tab:blue"),
            (f"B: {_label(b)}", [per_b[s] for s in seeds], r.mean_b, "0.6"))):
        ax.bar(x + (i - 0.5) * 0.4, rates, 0.4, color=colour, label=f"{label}: mean {mean:.1f} %")
        ax.axhline(mean, color=colour, ls="--", lw=1)
    ax.set_xticks(x, [str(s) for s in seeds])
    ax.set_xlabel("evaluation seed (the same start-goal pairs for A and B)")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    # Two lines: on one, a narrow figure (few seeds) cut the title off at both sides.
    ax.set_title(f"{a['scene']}, {r.n} seeds × {a['config'].get('episodes')} episodes: A − B = {r.diff:+.1f} points\n"
                 f"95 % CI [{r.ci95[0]:+.1f}, {r.ci95[1]:+.1f}], paired t {_p_is(r.p_ttest)}", fontsize=9)
    # Below the axes: inside, it hid the bars of seeds at 100 %.
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=1, frameon=False)
    fig.tight_layout()
    return fig
