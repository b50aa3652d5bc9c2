"""``solenoid-bench``: the benchmark suite, as sub-benchmarks (rows) of one command.

Rows (``--rows``, comma separated; default all):

=============  ===============================================================================
kernel         estimation kernel throughput on one core (``bench/bench_kernel.py``)
decode         SAMPLES decode throughput (``bench/bench_decode.py``)
plant          plant real-time factor (``bench/bench_plant.py``)
sim            simulator real-time factor and boards per core (``bench/bench_sim.py``)
ep             position error ratio Ep vs frequency (Eq. 22, Figs. 6/12)
realtime       real-time characteristic (Eq. 23, Figs. 7/13)
bandwidth      estimator -3 dB bandwidth (prescribed motion)
ef             force error ratio Ef vs frequency, contact (Eq. 25, Fig. 8)
weight         simultaneous estimation with a periodic 4.00 g weight (Figs. 9/10/14/15)
static         static accuracy over the stroke
noise          per-cycle position noise vs the Cramér-Rao bound
robustness     hot coil (+40 K) and I_dc = 0
latency        real-time characteristic and latency with one service and one board
scale          service CPU and memory per board, boards per core, latency vs boards
bilateral      bilateral controller through the whole pipeline vs the truth (:mod:`solenoid_bench.bilateral`)
multihost      services on two hosts (network namespaces), a controller on a third: latency, router
               restart, link cut, STATE streams one router carries (``bench/bench_multihost.py``)
faults         fault injection: hostile bus, identity collision, command flood, SIGTERM, bus-off
               (:mod:`solenoid_bench.faults`)
=============  ===============================================================================

Rows run only when named (long):

=============  ===============================================================================
soak           30 min of one board and one service: RSS slope, lost frames, latency over time
               (:mod:`solenoid_bench.soak`, also ``bench/bench_soak.py``; ``--short``: 60 s)
selfcal        issue 15: ``--self`` over the stroke (two profiles), stored on the board, unit spread,
               random-walk force, hot coil (:mod:`solenoid_bench.selfcal_row`, also ``bench/bench_selfcal.py``)
=============  ===============================================================================

The accuracy rows (ep ... robustness) calibrate the board first (the paper's Sect. 5, through the
pipeline; see :mod:`solenoid_bench.calib`) and then run all four estimation variants side by side
(inductance method (b) impedance / (a) Eq. 18 x force estimator kalman / direct), once with the
simulator's non-idealities on and once off (:data:`OFF_FLAGS`: all but viscous damping and ADC
noise, for the reasons given there). Everything end to end runs as separate
processes over udp_multicast CAN and loopback Zenoh, so the command must run in the private
network namespace: ``make bench`` does ``tools/in-netns .venv/bin/solenoid-bench``.

Each row writes ``<out-dir>/<name>.json`` (figures with units, settings, git revision, CPU) and
its PNGs; ``summary.json`` collects every goal. ``bench/make_readme_results.py`` turns that into
the README's results section. ``--short`` is the CI smoke mode (few frequencies, short dwell).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import __version__

ACCURACY_ROWS = ("ep", "realtime", "bandwidth", "ef", "weight", "static", "noise", "robustness")
SCALE_ROWS = ("latency", "scale")
LOOP_ROWS = ("bilateral",)
FAULT_ROWS = ("faults",)
SUB_ROWS = ("kernel", "decode", "plant", "sim", "force_delay")
NETNS_SUB_ROWS = ("multihost",)  # stand-alone scripts that need the private network namespace
ALL_ROWS = SUB_ROWS + ACCURACY_ROWS + SCALE_ROWS + LOOP_ROWS + NETNS_SUB_ROWS + FAULT_ROWS
#: rows that run only when named in ``--rows`` (the soak takes 30 min)
EXTRA_ROWS = ("soak", "selfcal")

#: "Non-idealities off": every simulator switch except two. Viscous damping stays on: it is the
#: model's only mechanical damping, and without it the mover rings at its natural frequency for
#: ever after every current change (``--ideal`` measures that ringing, not the estimator). ADC
#: noise stays on: SAMPLES frames carry 12-bit codes, so quantisation happens on the wire whatever
#: the simulator does, and without noise it is undithered: a 20 um motion changes the current
#: carrier by about 0.3 LSB, which an undithered quantiser renders with a 25 % gain error.
OFF_FLAGS = (
    "--no-saturation",
    "--no-eddy-currents",
    "--no-self-heating",
    "--no-adc-quantisation",
    "--no-dac-staircase",
    "--no-output-filter",
    "--no-supply-limit",
    "--no-coulomb-friction",
)


class Progress:
    """Rich progress bar on a terminal, plain lines otherwise (or with ``--plain``)."""

    def __init__(self, total: int, plain: bool):
        self.t0 = time.monotonic()
        self._rich = None
        if not plain and sys.stdout.isatty():
            try:
                from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
                from rich.progress import Progress as RichProgress

                self._rich = RichProgress(
                    TextColumn("[bold]{task.description}"),
                    BarColumn(),
                    TextColumn("{task.completed}/{task.total} runs"),
                    TimeElapsedColumn(),
                )
                self._rich.start()
                self._task = self._rich.add_task("solenoid-bench", total=total)
            except ImportError:
                self._rich = None
        self.total = total
        self.done = 0

    def log(self, msg: str) -> None:
        line = f"[{time.monotonic() - self.t0:7.1f} s] {msg}"
        if self._rich is not None:
            self._rich.console.print(line, highlight=False, markup=False)
        else:
            print(line, flush=True)

    def stage(self, name: str) -> None:
        if self._rich is not None:
            self._rich.update(self._task, description=name)
        self.log(f"== {name}")

    def advance(self) -> None:
        self.done += 1
        if self._rich is not None:
            self._rich.update(self._task, advance=1)
        else:
            print(f"[{time.monotonic() - self.t0:7.1f} s] progress {self.done}/{self.total} runs", flush=True)

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()


def _estimate_runs(rows: set[str], tags: list[str], short: bool) -> int:
    from . import accuracy as acc
    from . import scale

    n = 0
    if rows & set(ACCURACY_ROWS):
        per = 2
        if "ep" in rows or ("realtime" in rows and short):
            per += len(acc.ep_frequencies(short))
        if "realtime" in rows and not short:
            per += 1
        if "bandwidth" in rows:
            per += len(acc.bw_frequencies(short))
        if "ef" in rows:
            per += len(acc.ef_frequencies(short))
        if "weight" in rows:
            per += 1
        if rows & {"static", "noise", "robustness"}:
            per += len(acc.static_positions(short)) + 1
        if "robustness" in rows:
            per += len(acc.hot_positions(short))
        n += per * len(tags)
    if "latency" in rows:
        n += 1
    if "scale" in rows:
        n += len(scale.board_steps(short))
    n += len(rows & set(SUB_ROWS))
    n += len(rows & set(LOOP_ROWS))
    n += len(rows & set(NETNS_SUB_ROWS))
    if "faults" in rows:
        from . import faults

        n += len(faults.fault_names(short))
    n += len(rows & set(EXTRA_ROWS))
    return max(n, 1)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="solenoid-bench",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--short", action="store_true", help="smoke mode: few frequencies, short dwell (CI)")
    p.add_argument(
        "--rows",
        default=",".join(ALL_ROWS),
        help=f"rows to run (default all): {','.join(ALL_ROWS)}; only when named: {','.join(EXTRA_ROWS)}",
    )
    p.add_argument("--skip", default="", help="rows to leave out")
    p.add_argument(
        "--nonideal",
        default=None,
        help="simulator non-idealities for the accuracy rows: on, off or on,off (default on,off; --short: on)",
    )
    p.add_argument(
        "--calibration",
        choices=("tool", "bench"),
        default=None,
        help="calibration procedure: the project's solenoid-calibrate (default when installed) or the "
        "bench's own sweep with the service's fitting helpers",
    )
    p.add_argument(
        "--reuse-calibration",
        action="store_true",
        help="use the calibration files an earlier run left in the output directory (for re-running "
        "some rows; the calibration itself is not repeated)",
    )
    p.add_argument("--out-dir", type=Path, default=None, help="where the JSON and PNG go (default bench/results)")
    p.add_argument("--workdir", type=Path, default=None, help="process logs and configs (default: a temporary dir)")
    p.add_argument("--plain", action="store_true", help="plain progress lines instead of a progress bar")
    p.add_argument("--list", action="store_true", help="list the rows and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.list:
        print("\n".join(ALL_ROWS + EXTRA_ROWS))
        return 0
    rows = {r.strip() for r in args.rows.split(",") if r.strip()} - {r.strip() for r in args.skip.split(",")}
    unknown = rows - set(ALL_ROWS + EXTRA_ROWS)
    if unknown:
        print(
            f"solenoid-bench: error: unknown row(s) {', '.join(sorted(unknown))}; "
            f"rows: {', '.join(ALL_ROWS + EXTRA_ROWS)}",
            file=sys.stderr,
        )
        return 2
    tags = [t.strip() for t in (args.nonideal or ("on" if args.short else "on,off")).split(",") if t.strip()]
    if any(t not in ("on", "off") for t in tags):
        print("solenoid-bench: error: --nonideal takes on, off or on,off", file=sys.stderr)
        return 2

    from .report import RESULTS_DIR

    out_dir = (args.out_dir or RESULTS_DIR).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    mode = "short" if args.short else "full"
    needs_netns = bool(
        rows
        & (
            set(ACCURACY_ROWS)
            | set(SCALE_ROWS)
            | set(LOOP_ROWS)
            | set(NETNS_SUB_ROWS)
            | set(FAULT_ROWS)
            | set(EXTRA_ROWS)
        )
    )
    if needs_netns:
        from .rig import require_private_netns

        try:
            require_private_netns()
        except RuntimeError as err:
            print(f"solenoid-bench: error: {err}", file=sys.stderr)
            return 2
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="solenoid-bench-")
        workdir = Path(tmp.name)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    prog = Progress(_estimate_runs(rows, tags, args.short), args.plain)
    t_start = time.time()
    written: list[Path] = []
    errors: dict[str, str] = {}
    try:
        from . import calib

        procedure = args.calibration or ("tool" if calib.tool_available() else "bench")
        prog.log(f"calibration procedure: {procedure}")
        _run_all(
            rows, tags, args.short, mode, out_dir, workdir, prog, written, errors, procedure, args.reuse_calibration
        )
    finally:
        prog.close()
        wall = time.time() - t_start
        summary = write_summary(out_dir, written, errors, mode, wall, argv if argv is not None else sys.argv[1:])
        print_goals(summary)
        print(f"solenoid-bench ({mode}): {len(written)} result files in {out_dir}, wall time {wall:.0f} s")
        if tmp is not None:
            tmp.cleanup()
    return 1 if errors else 0


def _guard(label: str, errors: dict, prog: Progress, fn, *a, **kw):
    try:
        return fn(*a, **kw)
    except Exception as err:  # one failing row must not lose the others
        errors[label] = f"{type(err).__name__}: {err}"
        prog.log(f"!! {label} failed: {type(err).__name__}: {str(err)[:2000]}")
        prog.log(traceback.format_exc()[-3000:])
        return None


def _run_all(rows, tags, short, mode, out_dir, workdir, prog, written, errors, procedure="tool", reuse=False) -> None:
    from . import subbench

    for name, fn in (
        ("kernel", subbench.kernel),
        ("decode", subbench.decode),
        ("plant", subbench.plant),
        ("sim", subbench.sim),
        ("force_delay", subbench.force_delay),
        ("multihost", subbench.multihost),
    ):
        if name in rows:
            prog.stage(f"{name} (bench/bench_{name}.py)")
            r = _guard(name, errors, prog, fn, out_dir, short, prog.log)
            prog.advance()
            if r and "doc" in r:
                written.append(out_dir / f"{name}.json")
            elif r:
                errors[name] = f"skipped: {r.get('skipped', '')[:500]}"
    acc_rows = rows & set(ACCURACY_ROWS)
    if acc_rows:
        by_row = _accuracy(acc_rows, tags, short, out_dir, workdir, prog, errors, procedure, reuse)
        _accuracy_reports(acc_rows, by_row, mode, out_dir, prog, written, errors)
    if rows & set(SCALE_ROWS):
        _scale(rows, short, mode, out_dir, workdir, prog, written, errors)
    if "bilateral" in rows:
        from . import bilateral

        prog.stage("bilateral (solenoid_bench.bilateral)")
        r = _guard("bilateral", errors, prog, bilateral.row, out_dir, workdir / "bilateral", short, prog.log)
        prog.advance()
        if r is not None:
            written.append(r.write(out_dir))
    if "faults" in rows:
        from . import faults

        prog.stage("faults (solenoid_bench.faults)")
        r = _guard("faults", errors, prog, faults.row, out_dir, workdir / "faults", short, prog.log, prog.advance)
        if r is not None:
            written.append(r.write(out_dir))
    if "soak" in rows:
        from . import soak

        prog.stage("soak (solenoid_bench.soak)")
        r = _guard("soak", errors, prog, soak.row, out_dir, workdir / "soak", short, prog.log)
        prog.advance()
        if r is not None:
            written.append(r.write(out_dir))
    if "selfcal" in rows:
        from . import selfcal_row

        prog.stage("selfcal (solenoid_bench.selfcal_row)")
        r = _guard("selfcal", errors, prog, selfcal_row.row, out_dir, workdir / "selfcal", short, prog.log)
        prog.advance()
        if r is not None:
            written.append(r.write(out_dir))


def _reuse_calibration(out_dir: Path, tag: str):
    """The calibration files and record of an earlier run in ``out_dir`` (``--reuse-calibration``)."""
    from .report import Result

    files = {m: out_dir / f"calibration_{tag}_{m}.toml" for m in ("impedance", "eq18")}
    rec = out_dir / f"calibration_{tag}.json"
    if not all(p.exists() for p in files.values()) or not rec.exists():
        return None
    doc = json.loads(rec.read_text())
    res = Result(
        name=doc["benchmark"],
        title=doc["title"],
        paper=doc.get("paper", ""),
        mode=doc.get("mode", "full"),
        settings=doc.get("settings", {}),
        figures=doc.get("figures", []),
        goals=doc.get("goals", []),
        series=doc.get("series", {}),
        pngs=doc.get("pngs", []),
        notes=doc.get("notes", []),
    )
    res.note("reused by a later solenoid-bench run (--reuse-calibration)")
    return files, res


def _accuracy(rows, tags, short, out_dir, workdir, prog, errors, procedure: str = "tool", reuse: bool = False) -> dict:
    from . import accuracy as acc
    from . import calib
    from .rig import BusAddr, Rig
    from .runs import ALL_VARIANTS, Bench

    by_row: dict[str, dict] = {r: {} for r in ("ep", "realtime", "bandwidth", "ef", "weight", "static")}
    by_row["calibration"] = {}
    for k, tag in enumerate(tags):
        flags = () if tag == "on" else OFF_FLAGS
        with Rig(workdir / f"accuracy-{tag}") as rig:
            group = BusAddr.number(1 + k)
            prog.stage(f"calibration ({procedure}), non-idealities {tag}")
            if reuse:
                got = _reuse_calibration(out_dir, tag)
                if got:
                    prog.log(f"reusing {', '.join(p.name for p in got[0].values())}")
            if reuse and got:
                pass
            elif procedure == "tool":
                got = _guard(
                    f"calibration_{tag}", errors, prog, calib.run_tool, rig, group, flags, tag, short, out_dir, prog.log
                )
            else:
                cal_bench = Bench(rig, group, variants=calib.CAL_VARIANTS, sim_flags=flags, log=prog.log)
                cal_bench.start_services()
                try:
                    got = _guard(
                        f"calibration_{tag}", errors, prog, calib.run, cal_bench, tag, short, out_dir, prog.log
                    )
                finally:
                    cal_bench.stop_services()
            prog.advance()
            prog.advance()
            if not got:
                continue
            files, cal_res = got
            by_row["calibration"][tag] = cal_res
            hint = calib.rest_points(files["impedance"])
            bench = Bench(rig, group, variants=ALL_VARIANTS, sim_flags=flags, log=prog.log)
            bench.start_services({v.name: files[v.method] for v in ALL_VARIANTS})
            ctx = acc.Ctx(
                bench=bench, tag=tag, short=short, out_dir=out_dir, log=prog.log, hint=hint, progress=prog.advance
            )
            try:
                if "ep" in rows or ("realtime" in rows and short):
                    prog.stage(f"Ep vs frequency, non-idealities {tag}")
                    by_row["ep"][tag] = _guard(f"ep_{tag}", errors, prog, acc.measure_ep, ctx)
                if "realtime" in rows and not short:
                    prog.stage(f"real-time characteristic, non-idealities {tag}")
                    by_row["realtime"][tag] = _guard(f"realtime_{tag}", errors, prog, acc.measure_realtime, ctx)
                elif "realtime" in rows:
                    by_row["realtime"][tag] = {"note": "from the Ep sweep's 1 Hz run"}
                if "bandwidth" in rows:
                    prog.stage(f"estimator bandwidth, non-idealities {tag}")
                    by_row["bandwidth"][tag] = _guard(f"bandwidth_{tag}", errors, prog, acc.measure_bandwidth, ctx)
                if "ef" in rows:
                    prog.stage(f"Ef vs frequency (contact), non-idealities {tag}")
                    by_row["ef"][tag] = _guard(f"ef_{tag}", errors, prog, acc.measure_ef, ctx)
                if "weight" in rows:
                    prog.stage(f"periodic weight, non-idealities {tag}")
                    by_row["weight"][tag] = _guard(f"weight_{tag}", errors, prog, acc.measure_weight, ctx)
                if rows & {"static", "noise", "robustness"}:
                    prog.stage(f"static accuracy / noise / robustness, non-idealities {tag}")
                    by_row["static"][tag] = _guard(
                        f"static_{tag}",
                        errors,
                        prog,
                        acc.measure_static,
                        ctx,
                        with_noise="noise" in rows,
                        with_robustness="robustness" in rows,
                    )
            finally:
                bench.stop_services()
    return by_row


def _accuracy_reports(rows, by_row, mode, out_dir, prog, written, errors) -> None:
    from . import accuracy as acc

    def ok(d):
        return {t: v for t, v in d.items() if v}

    for res in by_row["calibration"].values():
        written.append(res.write(out_dir))
    jobs: list[tuple[str, Callable[..., Any], tuple[Any, ...]]] = []
    if "ep" in rows and ok(by_row["ep"]):
        jobs.append(("position_ep", acc.report_ep, (ok(by_row["ep"]), mode, out_dir)))
    if "realtime" in rows and ok(by_row["realtime"]):
        jobs.append(("realtime", acc.report_realtime, (ok(by_row["realtime"]), ok(by_row["ep"]), mode, out_dir)))
    if "bandwidth" in rows and ok(by_row["bandwidth"]):
        jobs.append(("bandwidth", acc.report_bandwidth, (ok(by_row["bandwidth"]), mode, out_dir)))
    if "ef" in rows and ok(by_row["ef"]):
        jobs.append(("force_ef", acc.report_ef, (ok(by_row["ef"]), mode, out_dir)))
    if "weight" in rows and ok(by_row["weight"]):
        jobs.append(("weight", acc.report_weight, (ok(by_row["weight"]), mode, out_dir)))
    st = ok(by_row["static"])
    if st:
        if "static" in rows:
            jobs.append(("static", acc.report_static, (st, mode, out_dir)))
        if "noise" in rows:
            jobs.append(("noise", acc.report_noise, (st, mode, out_dir)))
        if "robustness" in rows:
            jobs.append(("robustness", acc.report_robustness, (st, mode, out_dir)))
    for name, fn, a in jobs:
        res = _guard(f"report_{name}", errors, prog, fn, *a)
        if res is not None:
            res.settings.setdefault(
                "calibration", {t: r.settings.get("files") for t, r in by_row["calibration"].items()}
            )
            written.append(res.write(out_dir))
            prog.log(f"wrote {name}.json ({', '.join(res.pngs)})")


def _scale(rows, short, mode, out_dir, workdir, prog, written, errors) -> None:
    from . import accuracy as acc
    from . import scale
    from .rig import HUB_PORT_BASE, Rig

    # the subscriber follows the latency board only (plus the boards the runs ask about): light at scale
    single = None
    with Rig(workdir / "scale", hub_port=HUB_PORT_BASE + 1, follow=[(scale.PREFIX, scale.LATENCY_BOARD)]) as rig:
        if "latency" in rows:
            prog.stage("latency and Eq. 23, one service and one board")
            cal = out_dir / "calibration_on_impedance.toml"
            single = _guard(
                "latency", errors, prog, scale.measure_single, rig, short, prog.log, cal if cal.exists() else None
            )
            prog.advance()
        data = None
        if "scale" in rows:
            prog.stage("scale: boards per core, CPU, memory, latency")
            data = _guard("scale", errors, prog, scale.measure_scale, rig, short, prog.log, prog.advance)
    if data:
        res = _guard("report_scale", errors, prog, scale.report_scale, data, single, mode, out_dir)
        if res is not None:
            written.append(res.write(out_dir))
    if single and "latency" in rows:
        res = _guard(
            "report_latency",
            errors,
            prog,
            acc.report_realtime,
            {},
            {},
            mode,
            out_dir,
            single,
            name="latency",
            png="fig_latency.png",
        )
        if res is not None:
            written.append(res.write(out_dir))


def write_summary(out_dir: Path, written: list[Path], errors: dict, mode: str, wall_s: float, argv) -> dict:
    from .report import git_revision, machine

    path = out_dir / ("summary.json" if mode == "full" else "summary_short.json")
    # A run of some rows updates the summary of an earlier run in the same directory and mode:
    # the files it rewrote replace theirs, the others stay (each file keeps its own git revision).
    runs, names = [], []
    try:
        old = json.loads(path.read_text())
        if old.get("mode") == mode:
            runs = old.get("runs", [])
            names = [n for n in old.get("files", []) if (out_dir / n).exists()]
    except (OSError, ValueError):
        pass
    this: dict[str, Any] = {
        "command": "solenoid-bench " + " ".join(argv),
        "wall_s": wall_s,
        "files": [Path(p).name for p in written],
        "errors": errors,
        "git_rev": git_revision(),
        "finished_unix_s": time.time(),
    }
    runs = (runs + [this])[-20:]
    names = sorted(set(names) | set(this["files"]))
    goals = []
    for name in names:
        try:
            doc = json.loads((out_dir / name).read_text())
        except (OSError, ValueError):
            continue
        for g in doc.get("goals", []):
            goals.append({"benchmark": doc.get("benchmark", Path(name).stem), **g})
    full_runs = [r for r in runs if r["files"]]
    summary = {
        "schema": "solenoid-bench/summary/v1",
        "mode": mode,
        "git_rev": git_revision(),
        "machine": machine(),
        "command": this["command"],
        "wall_s": wall_s,
        "files": names,
        "goals": goals,
        "errors": errors,
        "finished_unix_s": time.time(),
        "runs": full_runs,
    }
    path.write_text(json.dumps(summary, indent=1, allow_nan=False, default=str) + "\n")
    return summary


def print_goals(summary: dict) -> None:
    rows = summary.get("goals", [])
    if not rows:
        return
    print(f"{'goal row':44} {'variant':18} {'ni':3} {'measured':>12} {'unit':9} {'met':5} goal")
    for g in rows:
        v = g.get("measured")
        vs = f"{v:.4g}" if isinstance(v, (int, float)) and v is not None else str(v)
        met = {True: "yes", False: "NO", None: "-"}[g.get("met")]
        print(
            f"{g['row'][:44]:44} {str(g.get('variant', ''))[:18]:18} {str(g.get('nonideal', ''))[:3]:3} "
            f"{vs:>12} {g.get('unit', ''):9} {met:5} {g.get('goal', '')}"
        )
    for k, v in summary.get("errors", {}).items():
        print(f"error in {k}: {v[:300]}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
