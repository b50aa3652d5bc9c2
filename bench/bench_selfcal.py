"""Self-calibration rows of issue 15: --self over the stroke, stored on the board, units, OU force, hot coil.

Simulator, calibration tool and services as processes; run inside the private network namespace,
from the repository root (not part of ``make test``; minutes to hours, depending on how long
``solenoid-calibrate --self`` takes per unit):

    tools/in-netns .venv/bin/python bench/bench_selfcal.py [--short] [--units N] [--profiles ds05a,tau0730]

The same measurement as ``solenoid-bench --rows selfcal`` (:mod:`solenoid_bench.selfcal_row`):
writes bench/results/selfcal.json and bench/results/fig_selfcal_*.png. A ``--self`` refusal or
timeout is recorded per board with its reason (the row goes on).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from solenoid_bench import selfcal_row
from solenoid_bench.report import RESULTS_DIR


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--short", action="store_true", help="CI smoke: one profile, 2 units, short dwell")
    p.add_argument("--units", type=int, default=None, help="units of the lot to calibrate (default 20; --short 2)")
    p.add_argument("--unit-seed", type=int, default=None, help="the lot (--unit-spread SEED; default 7)")
    p.add_argument("--unit-profile", default=None, help="profile of the lot (default ds05a)")
    p.add_argument("--profiles", type=_csv, default=None, help="profiles for the static/store/OU/hot rows")
    p.add_argument(
        "--parts",
        type=_csv,
        default=None,
        help=f"parts to run (default all): {','.join(selfcal_row.PARTS)}",
    )
    p.add_argument("--self-timeout-s", type=float, default=None, help="per --self run (default 1200; --short 600)")
    p.add_argument("--sweep-timeout-s", type=float, default=None, help="per DC sweep run (default 400)")
    p.add_argument("--ou-s", type=float, default=None, help="random-walk window, s (default 30; --short 6)")
    p.add_argument("--out-dir", type=Path, default=RESULTS_DIR, help="where selfcal.json and its PNGs go")
    p.add_argument("--workdir", type=Path, default=None, help="keep logs and calibration files here")
    a = p.parse_args(argv)
    unknown = set(a.parts or ()) - set(selfcal_row.PARTS)
    if unknown:
        p.error(f"unknown parts: {', '.join(sorted(unknown))}")
    kw = {
        "units": a.units,
        "unit_seed": a.unit_seed,
        "unit_profile": a.unit_profile,
        "profiles": a.profiles,
        "parts": a.parts,
        "self_timeout_s": a.self_timeout_s,
        "sweep_timeout_s": a.sweep_timeout_s,
        "ou_s": a.ou_s,
    }
    with tempfile.TemporaryDirectory(prefix="bench-selfcal-") as tmp:
        workdir = a.workdir if a.workdir is not None else Path(tmp)
        res = selfcal_row.row(a.out_dir, workdir, a.short, **kw)
    path = res.write(a.out_dir)
    for g in res.goals:
        print(f"{g['row']}: {g['measured']} {g['unit']} (goal {g['goal']}, met: {g['met']}) {g['limited_by']}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
