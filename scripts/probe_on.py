"""Probe model cards on one dataset's frames exactly as ``pcjepa train --monitor-probe`` does.

    python scripts/probe_on.py CARD [CARD ...] --data data/pusht [--frames 3000] [--seed 0] [--trust-card]

A run trained on another collection probes its latent on its own frames while it trains; this
reads every card on the same frames and splits instead (every 40th frame of each episode, at most
``--frames``, episode-disjoint splits drawn with ``--seed``), so runs on different data compare.
Prints one row per card: ridge test R² per property of the scene.
"""

from __future__ import annotations

import argparse

import torch

from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.monitor import ProbeMonitor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cards", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trust-card", action="store_true",
                    help="load cards written before cards were sealed (no card_sha256)")
    args = ap.parse_args()
    ds = open_dataset(args.data)
    monitor = ProbeMonitor(ds, frames=args.frames, seed=args.seed)
    for card in args.cards:
        wm = load_world_model(card, trust=args.trust_card)
        if wm.card["scene"] != ds.scene:
            raise SystemExit(f"{card} was trained on {wm.card['scene']!r}; {args.data} is {ds.scene!r}")
        with torch.no_grad():
            row = monitor(wm.model)
        print(card, " ".join(f"{k[len('probe_'):]}={v:.3f}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()
