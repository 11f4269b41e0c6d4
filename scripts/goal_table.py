"""The target-to-latent table of docs/goals.md (the paper's Table 4) from ``pcjepa eval`` outputs.

    python scripts/goal_table.py --scene cube --eval-dir work/eval --reference work/eval/cube-point-lewm-goal-cloud-3x10 \
        --random work/eval/cube-random-3x10 --out docs/goal_table_cube.md [--model point-delta-jepa] [--suffix=-10x50]

Reads the four evaluations ``scripts/target_heads.sh`` writes (``SCENE-MODEL-target-{mlp,mlp-z,
shortcut,shortcut-z}SUFFIX`` under ``--eval-dir``; ``SCENE-target-*``, as earlier runs named them,
where those are absent), checks that each ran on the reference's start-goal lists, and writes one
row per head with its paired difference to goal-cloud planning and the TOST p of "matches within
±10 points" (the paper's reading of its Table 4), then the reference and Random. A head with no
evaluation yet keeps its row, marked as such, beside the paper's cell.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_pcjepa.analysis import MODEL_TITLES
from torchrl_pcjepa.analysis.stats import check_same_lists, load_eval, paired_comparison, paired_rates

HEADS = (("MLP", False, "mlp"), ("Shortcut", False, "shortcut"), ("MLP", True, "mlp-z"), ("Shortcut", True, "shortcut-z"))
# Paper Table 4 (success %): MLP / shortcut without z_t, then with z_t, then the goal cloud.
PAPER = {("pusht", "point-lewm"): (85.0, 83.2, 83.8, 84.8, 84.8),
         ("cube", "point-lewm"): (65.2, 61.6, 66.0, 68.8, 65.4),
         ("tworoom", "point-lewm"): (87.4, 87.6, 88.4, 88.6, 87.2),
         ("pusht", "point-delta-jepa"): (71.8, 71.4, 70.8, 73.6, 71.2),
         ("cube", "point-delta-jepa"): (72.0, 78.8, 82.4, 83.2, 84.2),
         ("tworoom", "point-delta-jepa"): (100.0, 100.0, 100.0, 100.0, 100.0)}


def _head_eval(eval_dir: Path, scene: str, model: str, folder: str, suffix: str = "") -> Path:
    named = eval_dir / f"{scene}-{model}-target-{folder}{suffix}"
    return named if named.exists() or model != "point-lewm" else eval_dir / f"{scene}-target-{folder}{suffix}"


def _p(p: float) -> str:
    return "—" if p != p else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def table(scene: str, eval_dir: Path, reference: Path, random: Path, model: str = "point-lewm",
          suffix: str = "") -> str:
    ref, rnd = load_eval(reference), load_eval(random)
    check_same_lists(ref, rnd)
    paper = PAPER.get((scene, model), (None,) * 5)
    lines = [f"| target encoder | z_t | success % | Δ vs goal cloud [95 % CI] | paired p | TOST p (±10) "
             f"| paper ({MODEL_TITLES[model]}) % |", "|---|---|---|---|---|---|---|"]
    for (name, use_z, folder), theirs in zip(HEADS, paper):
        cell = "" if theirs is None else f"{theirs:.1f}"
        path = _head_eval(eval_dir, scene, model, folder, suffix)
        if not (path / "results.json").exists():
            lines.append(f"| {name} | {'✓' if use_z else '✗'} | not evaluated yet | | | | {cell} |")
            continue
        run = load_eval(path)
        check_same_lists(run, ref)
        r = paired_comparison(*paired_rates(run, ref))
        lines.append(f"| {name} | {'✓' if use_z else '✗'} | {run['mean']:.1f} ± {run['sd']:.1f} | "
                     f"{r.diff:+.1f} [{r.ci95[0]:+.1f}, {r.ci95[1]:+.1f}] | {_p(r.p_ttest)} | {_p(r.p_tost)} | {cell} |")
    lines.append(f"| *goal cloud* (reference) | | {ref['mean']:.1f} ± {ref['sd']:.1f} | | | | "
                 f"{'' if paper[4] is None else f'{paper[4]:.1f}'} |")
    lines.append(f"| Random | | {rnd['mean']:.1f} ± {rnd['sd']:.1f} | | | | |")
    lines.append(f"\n{len(ref['seeds'])} seeds × {ref['config']['episodes']} episodes, the same start-goal "
                 f"lists in every row; {ref['solved_at_start_percent']:.1f} % of the pairs start solved.")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--model", choices=sorted(MODEL_TITLES), default="point-lewm", help="the world model the heads serve")
    ap.add_argument("--eval-dir", type=Path, required=True, help="folder holding SCENE-MODEL-target-* evaluations")
    ap.add_argument("--reference", type=Path, required=True, help="goal-cloud evaluation on the same lists")
    ap.add_argument("--random", type=Path, required=True, help="Random's evaluation on the same lists")
    ap.add_argument("--suffix", default="", help="what follows the head's name in its folder (e.g. -10x50)")
    ap.add_argument("--out", type=Path, default=None, help="markdown file to write")
    args = ap.parse_args()
    text = table(args.scene, args.eval_dir, args.reference, args.random, args.model, args.suffix)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
