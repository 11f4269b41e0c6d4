"""Probe R² against windows seen, from the logs of runs trained with ``--monitor-probe``.

    python scripts/probe_curves.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] --out curves.png
        [--properties "agent position" "block angle (heading)"]

Each run's ``log.jsonl`` rows carry ``probe_<property>`` (ridge test R² at an epoch's end) and the
run's card its batch size, so runs of different batches line up by windows seen. One panel per
property; a run whose latent starts holding a property and loses it shows as a falling line.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def curves(run: Path, properties: list[str]) -> dict:
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    batch = json.loads((run / "model.json").read_text())["config"]["train"]["batch_size"]
    missing = [p for p in properties if f"probe_{p}" not in rows[0]]
    if missing:
        raise SystemExit(f"{run}: its log has no probe of {missing} (train with --monitor-probe)")
    return {p: ([r["step"] * batch for r in rows], [r[f"probe_{p}"] for r in rows]) for p in properties}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    ap.add_argument("--properties", nargs="+", default=["agent position", "block angle (heading)",
                                                         "block centre of mass"])
    ap.add_argument("--title", default="")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    runs = [r.split("=", 1) for r in args.runs]
    if any(len(r) != 2 for r in runs):
        ap.error("name each run as LABEL=RUN_DIR")
    fig, axes = plt.subplots(1, len(args.properties), figsize=(4.2 * len(args.properties), 3.6), sharey=True)
    # Every run gets its own colour (matplotlib's ten, then the tab20 pairs) and a marker and line
    # style that cycle, so no run beyond the styles' count is dropped.
    colours = [plt.get_cmap("tab10")(i % 10) if len(runs) <= 10 else plt.get_cmap("tab20")(i % 20)
               for i in range(len(runs))]
    styles = itertools.cycle(["-o", "--s", "-^", "--D", "-v", "--x", "-P", "--*"])
    for (label, run), style, colour in zip(runs, styles, colours):
        for ax, (x, y) in zip(axes, curves(Path(run), args.properties).values()):
            ax.plot(x, y, style, label=label, ms=4, color=colour)
    for ax, prop in zip(axes, args.properties):
        ax.set_title(prop, fontsize=9)
        ax.set_xlabel("training windows seen", fontsize=8)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("ridge probe, test R² (1: exact)", fontsize=8)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=min(4, len(runs)), fontsize=8,
               frameon=False)
    fig.suptitle(args.title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * -(-len(runs) // 4), 1, 0.95))
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
