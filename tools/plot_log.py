#!/usr/bin/env python3
"""Paper-style figures from a flightctl log directory (controller.csv written by --log DIR).

  python tools/plot_log.py LOGDIR [--out DIR]

Writes the 3-D trajectory and x-y track, rotor thrusts, the state observer (xi, xi_hat, e_D)
and the tracking errors as PNG files (default: into LOGDIR).
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

from sim_bridge.harness import plots  # noqa: E402
from flightctl import cli_args  # noqa: E402

CHANNELS = ("z", "phi", "theta", "psi")


NEEDED = ("t", "x", "y", "z", "x_ref", "y_ref", "z_ref", "t1", "t2", "t3", "t4",
          *(f"{p}_{c}" for p in ("xi", "xi_des", "xi_hat") for c in CHANNELS))


def _read_columns(csv_path: Path) -> dict:
    """The NEEDED columns of a controller.csv as float arrays; ValueError naming file:line."""
    try:
        with open(csv_path, newline="", encoding="utf-8") as file:
            reader = csv.reader(file)
            header = next(reader, None)
            if header is None:
                raise ValueError(f"{csv_path}: empty (no header, no control steps logged)")
            missing = [n for n in NEEDED if n not in header]
            if missing:
                raise ValueError(f"{csv_path}:1: not a flightctl controller.csv (no column {missing[0]!r})")
            index = [header.index(n) for n in NEEDED]
            rows = []
            for line_number, row in enumerate(reader, 2):
                try:
                    rows.append([float(row[i]) for i in index])
                except (ValueError, IndexError):
                    raise ValueError(f"{csv_path}:{line_number}: not a row of numbers") from None
    except UnicodeDecodeError:
        raise ValueError(f"{csv_path}: not a text file") from None
    if not rows:
        raise ValueError(f"{csv_path}: no control steps logged")
    data = np.array(rows)
    return {name: data[:, k] for k, name in enumerate(NEEDED)}


def load_record(csv_path: Path) -> dict:
    data = _read_columns(csv_path)

    def cols(*names):
        return np.column_stack([data[n] for n in names])

    def per_channel(prefix):
        return cols(*(f"{prefix}_{c}" for c in CHANNELS))

    xi, xi_hat = per_channel("xi"), per_channel("xi_hat")
    return {"t": cols("t"), "position": cols("x", "y", "z"), "position_ref": cols("x_ref", "y_ref", "z_ref"),
            "xi": xi, "xi_des": per_channel("xi_des"), "xi_hat": xi_hat, "observer_error": xi_hat - xi,
            "thrusts": cols("t1", "t2", "t3", "t4")}


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", help="log directory (or its controller.csv)")
    ap.add_argument("--out", help="where to write the PNGs (default: the log directory)")
    args = ap.parse_args(argv)
    path = Path(args.log)
    csv_path = path / "controller.csv" if path.is_dir() else path
    out = Path(args.out) if args.out else csv_path.parent
    try:
        cli_args.check_output_dir("--out", out)
        cli_args.check_input_file("log", csv_path)
        rec = load_record(csv_path)  # all of it read and checked before anything is written
        out.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:
        print(f"plot_log: {exc}", file=sys.stderr)
        return 2
    plots.trajectory_3d(rec, out / "trajectory.png", f"Trajectory ({csv_path.parent.name})")
    plots.rotor_thrusts(rec, out / "thrusts.png", "Rotor thrusts")
    plots.state_observer(rec, out / "observer.png", "State observer")
    plots.tracking_errors({"flight": rec}, out / "errors.png", "Tracking errors")
    print(f"wrote trajectory.png, thrusts.png, observer.png, errors.png to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
