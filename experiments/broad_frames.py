"""Where the hull says little: per-frame errors of saved Table 1 tracks on the frames
where M5's likelihood width nu_t is broad, against the rest.

    python experiments/broad_frames.py landed=DIR [variant=DIR ...] [--factor 4] [--json]

Each DIR is a `jaxvh table1` output folder (its tracks/ hold one .npz per motion,
clip, camera count, subject and method; `table1.saved_tracks` reads its test
subjects'). For every (clip, cameras, subject) of the first folder's M5 tracks, the
broad frames are those whose nu_t exceeds `--factor` times its median over the
sequence (the frames where the reliability of f^-1 of the hull drops and the carving
acts, *Table 1 on the studio*); prints the mean per-frame RMS joint-angle error
(degrees) of every method of every folder on those frames and on the rest. The first folder's frames are used for all, so methods compare on the
same frames.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import table1


def _mean(errors: np.ndarray) -> float | None:
    """Mean degrees, to 0.01; None for no frames."""
    return round(float(errors.mean()), 2) if errors.size else None


def broad_frames(folders: dict[str, Path], factor: float = 4.0) -> dict:
    """{sequence: {"frames": broad count, "NAME METHOD": [broad mean, rest mean]}}."""
    tracks = {name: table1.saved_tracks(folder) for name, folder in folders.items()}
    first = next(iter(tracks.values()))
    result = {}
    for seq, methods in first.items():
        if "M5" not in methods:
            continue
        nu = np.load(methods["M5"])["likelihood_width"]
        broad = nu > factor * np.median(nu)
        row = {"frames": int(broad.sum())}
        for name, found in tracks.items():
            for method, path in found.get(seq, {}).items():
                e = np.load(path)["rms_deg"]
                row[f"{name} {method}"] = [_mean(e[broad]), _mean(e[~broad])]
        result[seq] = row
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="NAME=DIR, a table1 output folder each")
    ap.add_argument("--factor", type=float, default=4.0,
                    help="broad: nu_t above this many times its median")
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    args = ap.parse_args()
    result = broad_frames(table1.output_folders(ap, args.folders), args.factor)
    if not result:
        raise SystemExit("no M5 tracks in the first folder")
    print("mean per-frame RMS error, degrees: broad frames / the rest")
    for seq, row in result.items():
        errors = {k: v for k, v in row.items() if k != "frames"}
        cells = "  ".join(f"{k} {'-' if b is None else b}/{r}" for k, (b, r) in errors.items())
        print(f"{seq} ({row['frames']} broad): {cells}")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
