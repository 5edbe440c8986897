"""Frames with the limbs swapped left for right in saved Table 1 tracks, and how long
each method stays swapped once it is.

    python experiments/limb_swaps.py NAME=DIR [NAME=DIR ...] [--limbs legs]
        [--sequence walking-crawl-loose-c8-s3] [--methods M3,M4,M5]
        [--out limb_swaps.png] [--json]

Each DIR is a `jaxvh table1` output folder (`table1.saved_tracks`: its test subjects;
every track holds `evaluate.limbs_swapped`). Per folder, cell (motion, clip, clothing,
cameras) and method, over the cell's test subjects: the share of the decidable frames
with the limbs swapped, and the episodes (runs of consecutive swapped frames), their
count, mean and longest length in frames. A tracker that follows a swapped detection
and is held there by its dynamics has fewer, longer episodes than the detection. The
figure (`--out`, PNG) shows, per folder that holds it, the per-frame RMS error of one
sequence (`--sequence`, by default the first folder's first) for `--methods`, with each
method's swapped frames marked beneath the curves.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import table1

from jaxvh import evaluate

LIMBS = [limbs for limbs, _ in evaluate.SWAP_HINGES]


def episodes(flags) -> list[tuple[int, int]]:
    """(start, length) of each run of consecutive frames flagged 1 in (T,) flags of 1.0,
    0.0 or NaN (NaN ends a run)."""
    on = np.concatenate([[False], np.asarray(flags) == 1, [False]])
    edges = np.flatnonzero(on[1:] != on[:-1])
    return [(int(a), int(b - a)) for a, b in zip(edges[::2], edges[1::2])]


def summary(tracks: dict[str, dict], limbs: str = "legs") -> dict:
    """{folder name: {cell: {method: {"swapped_pct", "episodes", "mean_episode_frames",
    "longest_episode_frames"}}}} over each cell's test subjects, from {folder name:
    `table1.saved_tracks(folder)`}."""
    column = LIMBS.index(limbs)
    out = {}
    for name, found in tracks.items():
        cells: dict[str, dict[str, list]] = {}
        for seq, methods in found.items():
            cell = seq.rsplit("-s", 1)[0]
            for method, path in methods.items():
                with np.load(path) as f:
                    cells.setdefault(cell, {}).setdefault(method, []).append(
                        f["limbs_swapped"][:, column])
        out[name] = {cell: {method: _row(flags) for method, flags in sorted(by.items())}
                     for cell, by in sorted(cells.items())}
    return out


def _row(flags: list[np.ndarray]) -> dict:
    runs = [n for f in flags for _, n in episodes(f)]
    pct = table1.share_pct(np.concatenate(flags))
    return {"swapped_pct": None if np.isnan(pct) else round(pct, 2),
            "episodes": len(runs),
            "mean_episode_frames": round(float(np.mean(runs)), 2) if runs else None,
            "longest_episode_frames": max(runs, default=0)}


def figure(tracks: dict[str, dict], sequence: str | None, methods: list[str], limbs: str,
           path: Path) -> str:
    """Per folder that holds the sequence ({folder name: `table1.saved_tracks`}), its
    per-frame RMS error of `methods` with their swapped frames beneath; saves a PNG at
    path and returns the sequence drawn."""
    column = LIMBS.index(limbs)
    sequence = sequence or next(iter(next(iter(tracks.values()))))
    tracks = {name: found for name, found in tracks.items() if sequence in found}
    if not tracks:
        raise ValueError(f"no folder has tracks of {sequence}")
    fig, axes = plt.subplots(len(tracks), 1, figsize=(10, 2.8 * len(tracks)), sharex=True,
                             squeeze=False)
    for ax, (name, found) in zip(axes[:, 0], tracks.items()):
        top = 0.0
        for k, method in enumerate(methods):
            if method not in found[sequence]:
                raise ValueError(f"folder {name} has no {method} track of {sequence}")
            with np.load(found[sequence][method]) as f:
                err, flags = f["rms_deg"], f["limbs_swapped"][:, column]
            line, = ax.plot(err, lw=1, label=method)
            top = max(top, float(err.max()))
            ax.broken_barh(episodes(flags), (-(k + 1) * 3.0, 2.0), color=line.get_color())
        ax.set_ylim(-(len(methods) + 0.5) * 3.0, top * 1.05)
        ax.set_yticks([t for t in ax.get_yticks() if 0 <= t <= top * 1.05])
        ax.set_ylabel("RMS error, deg")
        ax.set_title(f"{name}: {sequence} (bars: frames with the {limbs} swapped)",
                     fontsize=9)
        ax.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return sequence


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="NAME=DIR, a table1 output folder each")
    ap.add_argument("--limbs", default="legs", choices=LIMBS)
    ap.add_argument("--sequence", default=None,
                    help="the figure's sequence, motion-clip-clothing-cC-sS")
    ap.add_argument("--methods", default="M3,M4,M5", help="the figure's methods")
    ap.add_argument("--out", type=Path, default=Path("limb_swaps.png"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    args = ap.parse_args(argv)
    tracks = {name: table1.saved_tracks(folder)
              for name, folder in table1.output_folders(ap, args.folders).items()}
    result = {"limbs": args.limbs, "cells": summary(tracks, args.limbs)}
    print(f"{'folder':14s} {'cell':32s} {'method':6s} {'swapped %':>9s} {'episodes':>8s} "
          f"{'mean len':>8s} {'longest':>7s}")
    for name, cells in result["cells"].items():
        for cell, rows in cells.items():
            for method, r in rows.items():
                pct = "-" if r["swapped_pct"] is None else f"{r['swapped_pct']:.1f}"
                mean = "-" if r["mean_episode_frames"] is None else f"{r['mean_episode_frames']:.1f}"
                print(f"{name:14s} {cell:32s} {method:6s} {pct:>9s} {r['episodes']:8d} "
                      f"{mean:>8s} {r['longest_episode_frames']:7d}")
    result["figure"] = {"path": str(args.out), "sequence": figure(
        tracks, args.sequence, [m for m in args.methods.split(",") if m], args.limbs,
        args.out)}
    print(f"figure of {result['figure']['sequence']} -> {args.out}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
