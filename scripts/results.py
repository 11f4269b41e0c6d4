"""The results table and plot of docs/results.md from ``pcjepa eval`` outputs.

    python scripts/results.py --pair cube work/eval/cube-point-lewm work/eval/cube-random \
                              --pair tworoom work/eval/tworoom-point-lewm work/eval/tworoom-random --out docs

Each ``--pair SCENE MODEL RANDOM`` names a model's evaluation and Random's on the same start-goal
lists (checked as ``pcjepa compare`` checks them). A model is named by the card in ``checkpoints/``
whose weights it evaluated (matched by SHA-256), wherever the evaluated file lay. Writes ``results_table.md`` (our success beside
the paper's Table 2, with the paired comparison against Random), ``results.png`` and the rows as
``results_rows.json``; ``--keep docs/results_rows.json`` carries the rows of an earlier run whose
evaluation folders are not at hand, except those a ``--pair`` measures again (same scene and card).
"""

from __future__ import annotations

import argparse
import json
from textwrap import fill
from pathlib import Path

import numpy as np

from torchrl_pcjepa.analysis.stats import check_same_lists, load_eval, paired_comparison, paired_rates

# Paper Table 2 (success %, 10 seeds × 50 episodes), per model.
PAPER = {"point-lewm": {"tworoom": 87.0, "reacher": 80.4, "pusht": 83.6, "cube": 66.0},
         "point-delta-jepa": {"tworoom": 100.0, "reacher": 77.6, "pusht": 70.8, "cube": 83.4},
         "vox-wm": {"tworoom": 81.4, "reacher": 54.4, "pusht": 35.2, "cube": 63.4}}
PAPER_RANDOM = {"tworoom": 25.2, "reacher": 10.8, "pusht": 2.4, "cube": 46.0}
TITLES = {"tworoom": "Two-Room", "reacher": "Reacher3D", "pusht": "Push-T", "cube": "Cube"}
KINDS = {"point-lewm": "Point-LeWM", "point-delta-jepa": "Point-Delta-JEPA", "vox-wm": "Vox-WM"}


CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def evaluated_card(evaluation: dict, folder: Path = CHECKPOINTS) -> tuple[Path, bool]:
    """The card whose weights the evaluation ran (by SHA-256) and whether it ships: a card in
    ``folder``, else one kept in ``folder/measured``, else the evaluated card."""
    sha = (evaluation.get("identity") or {}).get("weights_sha256")
    for shipped, cards in ((True, folder.glob("*.json")), (False, (folder / "measured").glob("*.json"))):
        for card in sorted(cards):
            if sha is not None and json.loads(card.read_text()).get("weights_sha256") == sha:
                return card, shipped
    return Path(evaluation.get("checkpoint") or "?"), False


def rows(pairs) -> list[dict]:
    out = []
    for scene, model_dir, random_dir in pairs:
        model, random = load_eval(model_dir), load_eval(random_dir)
        check_same_lists(model, random)
        if model["scene"] != scene:
            raise ValueError(f"{model_dir} evaluates scene {model['scene']!r}, not {scene!r}")
        r = paired_comparison(*paired_rates(model, random))
        card, shipped = evaluated_card(model)
        name = f"measured/{card.name}" if card.parent == CHECKPOINTS / "measured" else card.name
        out.append({"scene": scene, "model": name, "shipped": shipped, "kind": json.loads(card.read_text())["model"], "ours": r.mean_a,
                    "ours_sd": model["sd"], "random": r.mean_b, "random_sd": random["sd"], "diff": r.diff,
                    "ci95": r.ci95, "p": r.p_ttest, "seeds": r.n, "episodes": model["config"]["episodes"],
                    "solve": model.get("solve_seconds_mean")})
    return out


def table(results: list[dict]) -> str:
    lines = ["| scene | model | ours % | Random % (ours) | Δ vs Random [95 % CI] | paired p | "
             "paper, same model % | paper Random % | seeds × episodes | mean CEM solve (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        # a kept row may carry only the bound an earlier table printed
        p = r["p"] if isinstance(r["p"], str) else "< 0.001" if r["p"] < 0.001 else f"{r['p']:.3f}"
        solve = "" if r["solve"] is None else f"{r['solve']:.2f}"
        lines.append(f"| {TITLES[r['scene']]} | `{r['model']}` | {r['ours']:.1f} ± {r['ours_sd']:.1f} | "
                     f"{r['random']:.1f} ± {r['random_sd']:.1f} | {r['diff']:+.1f} [{r['ci95'][0]:+.1f}, "
                     f"{r['ci95'][1]:+.1f}] | {p} | {PAPER[r['kind']][r['scene']]:.1f} | {PAPER_RANDOM[r['scene']]:.1f} | "
                     f"{r['seeds']} × {r['episodes']} | {solve} |")
    return "\n".join(lines)


def _variant(row: dict) -> str:
    """What a card's name adds to its scene and model (``measured/pusht-point-lewm-cpu-256-tokens``:
    " (256 tokens)"), so that two bars of one scene and model read apart."""
    rest = Path(row["model"]).stem.removeprefix(f"{row['scene']}-{row['kind']}-cpu").strip("-")
    return f" ({rest.replace('-', ' ')})" if rest else ""


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(results))
    fig, ax = plt.subplots(figsize=(1.9 * len(results) + 2.5, 3.8))
    ax.bar(x - 0.18, [r["random"] for r in results], 0.36, yerr=[r["random_sd"] for r in results], capsize=3,
           color="0.65", label="Random (ours)")
    # rows kept from before the field existed were all shipped models
    shipped = np.array([r.get("shipped", True) for r in results])
    for mask, label, colour in ((shipped, "model, CPU preset, shipped", "tab:blue"),
                                (~shipped, "model, CPU preset, measured (not shipped)", "lightsteelblue")):
        if mask.any():
            ax.bar(x[mask] + 0.18, [r["ours"] for r, m in zip(results, mask) if m], 0.36,
                   yerr=[r["ours_sd"] for r, m in zip(results, mask) if m], capsize=3, color=colour, label=label)
    for j, r in enumerate(results):
        ax.scatter([j - 0.18, j + 0.18], [PAPER_RANDOM[r["scene"]], PAPER[r["kind"]][r["scene"]]], marker="D", s=45,
                   color="tab:red", edgecolors="k", zorder=3, label="paper, Table 2 (same bar)" if j == 0 else None)
    # A long variant gets lines of its own, so that neighbouring labels do not run into each other.
    ax.set_xticks(x, [f"{TITLES[r['scene']]}\n{KINDS[r['kind']]}\n{fill(_variant(r).strip(), 20)}\n"
                      f"{r['seeds']} × {r['episodes']}".replace("\n\n", "\n")
                      for r in results])
    ax.set_ylim(0, 112)  # room for a bar's sd above 100 %
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success % (mean ± sd over seeds)")
    ax.set_title("Planning success on the paper's protocol (seeds × episodes under each pair)", fontsize=10,
                 pad=26)
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1.0), ncol=4, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair", nargs=3, action="append", default=[], metavar=("SCENE", "MODEL_EVAL", "RANDOM_EVAL"))
    ap.add_argument("--keep", help="results_rows.json of an earlier run, for the rows no --pair measures")
    ap.add_argument("--out", default="docs")
    args = ap.parse_args()
    results = rows(args.pair)
    if args.keep:
        measured = {(r["scene"], r["model"]) for r in results}
        results = [r for r in json.loads(Path(args.keep).read_text())
                   if (r["scene"], r["model"]) not in measured] + results
    if not results:
        ap.error("nothing to tabulate: give --pair or --keep")
    # scene by scene, shipped models first
    order = list(TITLES)
    results.sort(key=lambda r: (order.index(r["scene"]), not r.get("shipped", True), r["model"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results_table.md").write_text(table(results) + "\n")
    (out / "results_rows.json").write_text(json.dumps(results, indent=1) + "\n")
    # The figure shows the shipped models (the table lists every row): one bar pair per model reads at a glance.
    plot([r for r in results if r.get("shipped", True)] or results, out / "results.png")
    print(table(results))
    print(f"wrote {out / 'results_table.md'} and {out / 'results.png'}")


if __name__ == "__main__":
    main()
