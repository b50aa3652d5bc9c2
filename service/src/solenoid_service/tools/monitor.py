"""``solenoid-monitor``: a Zenoh subscriber showing every online board's live values.

It is also the reference for subscribing from your own program: open a session,
subscribe to ``<prefix>/*/state``, decode with
:func:`solenoid_protocol.payloads.decode_state` (or the byte layout in
PROTOCOL.md from any language), and watch ``<prefix>/*/alive`` liveliness to know
which boards are online.

Until the first estimate arrives (and again after a silence) it says on stderr what it is
waiting for and where. ``--plot FIELD[,FIELD...]`` draws a live matplotlib plot of STATE fields
over a rolling window instead of the table (one subplot per field, one line per board);
``--plot-save FILE.png`` draws it headless (Agg) for ``--duration`` seconds and writes the PNG.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import threading
import time
from dataclasses import dataclass, field

from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import explicit_json5

from .. import __version__
from ..errors import MissingExtraError
from ..extras import available, require

#: STATE fields --plot can draw (SI units, as in the payload)
PLOT_FIELDS = tuple(
    f
    for f in pl.STATE_DTYPE.names
    if f not in ("version", "flags", "seq", "t_ns", "sample_index") and not f.startswith("reserved")
)
SILENCE_S = 3.0  # this long without an estimate and the monitor says again what it waits for


@dataclass
class BoardView:
    last: pl.State | None = None
    count: int = 0
    t_first: float = field(default_factory=time.monotonic)
    online: bool = False
    rate_hz: float = 0.0
    _rate_t: float = field(default_factory=time.monotonic)
    _rate_n: int = 0


def flags_text(flags: int) -> str:
    names = [f.name.lower() for f in pl.StateFlags if f & flags and f is not pl.StateFlags.VALID]
    return ("valid " if flags & pl.StateFlags.VALID else "INVALID ") + ",".join(names)


def zenoh_config(args):
    import os

    import zenoh

    path = args.zenoh_config or (
        None if args.zenoh_connect_given else os.environ.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV)
    )
    if path:
        return zenoh.Config.from_file(path)
    # The service watched may be another host's: the user's endpoints, checked for form only.
    return zenoh.Config.from_json5(
        explicit_json5(mode="peer", connect=args.zenoh_connect, multicast_scouting=False, allow_non_loopback=True)
    )


class Monitor:
    def __init__(self, session, prefix: str, history_s: float = 0.0) -> None:
        self.prefix = prefix
        self.boards: dict[str, BoardView] = {}
        self.lock = threading.Lock()
        self.errors = 0
        self.last_rx: float | None = None  # monotonic time of the last estimate received
        self.history_s = history_s  # > 0: keep this many seconds of estimates per board (--plot)
        self.history: dict[str, collections.deque] = {}
        self._sub = session.declare_subscriber(f"{prefix}/*/state", self._on_state)
        self._live = session.liveliness().declare_subscriber(f"{prefix}/*/alive", self._on_alive, history=True)

    def _board(self, key: str) -> str:
        return key[len(self.prefix) + 1 :].split("/")[0]

    def _on_state(self, sample) -> None:
        try:
            st = pl.decode_state(sample.payload.to_bytes())
        except pl.DecodeError:
            self.errors += 1
            return
        with self.lock:
            name = self._board(str(sample.key_expr))
            v = self.boards.setdefault(name, BoardView())
            self.last_rx = time.monotonic()
            if self.history_s > 0:
                h = self.history.setdefault(name, collections.deque())
                h.append(st)
                while h and st.t_ns - h[0].t_ns > self.history_s * 1e9:
                    h.popleft()
            v.last = st
            v.count += 1
            v._rate_n += 1
            now = time.monotonic()
            if now - v._rate_t >= 1.0:
                v.rate_hz = v._rate_n / (now - v._rate_t)
                v._rate_t, v._rate_n = now, 0

    def _on_alive(self, sample) -> None:
        import zenoh

        with self.lock:
            v = self.boards.setdefault(self._board(str(sample.key_expr)), BoardView())
            v.online = sample.kind == zenoh.SampleKind.PUT

    def rows(self) -> list[dict]:
        out = []
        now_ns = time.time_ns()
        with self.lock:
            for name, v in sorted(self.boards.items()):
                s = v.last
                out.append(
                    {
                        "board": name,
                        "online": v.online,
                        "rate_hz": round(v.rate_hz, 1),
                        "estimates": v.count,
                        **(
                            {}
                            if s is None
                            else {
                                "position_mm": s.position_m * 1e3,
                                "velocity_mm_s": s.velocity_m_s * 1e3,
                                "force_ext_mn": s.force_ext_n * 1e3,
                                "force_mag_mn": s.force_mag_n * 1e3,
                                "inductance_mh": s.inductance_h * 1e3,
                                "resistance_ohm": s.resistance_ohm,
                                "temperature_c": s.temperature_c,
                                "current_dc_ma": s.current_dc_a * 1e3,
                                "voltage_dc_v": s.voltage_dc_v,
                                "flags": flags_text(s.flags),
                                "age_ms": (now_ns - s.t_ns) / 1e6,
                            }
                        ),
                    }
                )
        return out

    def series(self, fields: list[str]) -> dict[str, tuple[list[int], dict[str, list[float]]]]:
        """Per board: the kept estimates' times [ns] and each field's values (for --plot)."""
        with self.lock:
            snap = {b: list(h) for b, h in self.history.items()}
        return {
            b: ([s.t_ns for s in h], {f: [getattr(s, f) for s in h] for f in fields}) for b, h in sorted(snap.items())
        }

    def close(self) -> None:
        self._sub.undeclare()
        self._live.undeclare()


COLUMNS = [
    ("board", "board", "{}"),
    ("online", "online", "{}"),
    ("rate_hz", "Hz", "{:.0f}"),
    ("position_mm", "x [mm]", "{:.4f}"),
    ("force_ext_mn", "F_ext [mN]", "{:.2f}"),
    ("force_mag_mn", "F_mag [mN]", "{:.2f}"),
    ("inductance_mh", "L [mH]", "{:.4f}"),
    ("resistance_ohm", "R [Ω]", "{:.2f}"),
    ("temperature_c", "T [°C]", "{:.1f}"),
    ("current_dc_ma", "I_dc [mA]", "{:.2f}"),
    ("age_ms", "age [ms]", "{:.2f}"),
    ("flags", "flags", "{}"),
]


def render_table(rows: list[dict], caption: str | None = None):
    from rich.table import Table

    t = Table(title="solenoid boards", expand=False, caption=caption)
    for _, head, _ in COLUMNS:
        t.add_column(head, justify="right")
    for r in rows:
        t.add_row(*[(fmt.format(r[k]) if k in r and r[k] is not None else "-") for k, _, fmt in COLUMNS])
    return t


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="solenoid-monitor", description="Live view of every online solenoid board on Zenoh."
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--prefix", default=pl.DEFAULT_PREFIX, help="key prefix (default %(default)s)")
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a standard Zenoh JSON5 config file (overrides --zenoh-connect; default: $ZENOH_CONFIG if set)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--plain", action="store_true", help="print a text line per board each second (no live table)")
    p.add_argument("--json", action="store_true", help="print one JSON object per board each second")
    p.add_argument("--period", type=float, default=1.0, help="refresh period in seconds (default %(default)s)")
    p.add_argument(
        "--plot",
        metavar="FIELD[,FIELD...]",
        help=f"live plot of these STATE fields instead of the table (needs the [plot] extra): {','.join(PLOT_FIELDS)}",
    )
    p.add_argument(
        "--plot-window",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="rolling window of --plot (default %(default)s s)",
    )
    p.add_argument(
        "--plot-save",
        metavar="FILE.png",
        help="with --plot: draw headless (no window) until --duration ends, then write this PNG",
    )
    return p


def endpoint_text(args) -> str:
    return args.zenoh_config if args.zenoh_config else ", ".join(args.zenoh_connect)


class Waiting:
    """Says on stderr what the monitor waits for: at start, and after every silence."""

    def __init__(self, mon: Monitor, args) -> None:
        self.mon, self.text = mon, f"waiting for {mon.prefix}/*/state on {endpoint_text(args)}\u2026"
        self.said = False
        self.silent_since = time.monotonic()

    def line(self) -> str | None:
        """The waiting text while nothing arrives (None once estimates flow)."""
        last = self.mon.last_rx
        if last is not None and time.monotonic() - last < SILENCE_S:
            self.said = False
            return None
        return self.text

    def tick(self) -> None:
        text = self.line()
        if text is not None and not self.said:
            print(f"solenoid-monitor: {text}", file=sys.stderr, flush=True)
            self.said = True


def parse_plot_fields(text: str) -> list[str]:
    fields = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in fields if f not in PLOT_FIELDS]
    if not fields or bad:
        raise ValueError(f"--plot: unknown field(s) {','.join(bad) or text!r}; choose from {','.join(PLOT_FIELDS)}")
    return fields


def run_plot(mon: Monitor, fields: list[str], args, deadline: float | None, waiting: Waiting) -> int:
    """--plot: one subplot per field, one line per board, redrawn every --period over the window."""
    import matplotlib

    if args.plot_save:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    fig, axes = plt.subplots(len(fields), 1, figsize=(9, 2.2 * len(fields) + 0.8), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for ax, f in zip(axes, fields):
        ax.set_ylabel(f)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(f"time [s] (rolling {args.plot_window:g} s)")
    title = fig.suptitle("solenoid-monitor")
    lines: dict[tuple[str, str], object] = {}

    def update(_frame=None):
        waiting.tick()
        data = mon.series(fields)
        t_end = max((t[-1] for t, _ in data.values() if t), default=0)
        for board, (t, values) in data.items():
            x = [(ti - t_end) / 1e9 for ti in t]
            for ax, f in zip(axes, fields):
                ln = lines.get((board, f))
                if ln is None:
                    (ln,) = ax.plot([], [], lw=1.0, label=board)
                    lines[board, f] = ln
                    ax.legend(loc="upper left", fontsize="small")
                ln.set_data(x, values[f])
        for ax in axes:
            ax.set_xlim(-args.plot_window, 0.0)
            ax.relim()
            ax.autoscale_view(scalex=False)
        title.set_text(waiting.line() or f"solenoid-monitor: {len(data)} board(s)")
        return list(lines.values())

    if args.plot_save:
        while deadline is None or time.monotonic() < deadline:
            time.sleep(args.period if deadline is None else max(0.0, min(args.period, deadline - time.monotonic())))
            update()
        update()
        n_points = sum(len(t) for t, _ in mon.series(fields).values())
        meta = {"fields": fields, "boards": sorted(mon.series(fields)), "lines": len(lines), "points": n_points}
        fig.savefig(args.plot_save, dpi=90, metadata={"Description": json.dumps(meta)})
        plt.close(fig)
        print(
            f"wrote {args.plot_save}: {len(lines)} line(s), {len(fields)} field(s) x {len(meta['boards'])} "
            f"board(s), {n_points} estimates",
            flush=True,
        )
        return 0
    anim = FuncAnimation(fig, update, interval=max(1, int(args.period * 1000)), cache_frame_data=False)
    if deadline is not None:
        timer = fig.canvas.new_timer(interval=max(1, int((deadline - time.monotonic()) * 1000)))
        timer.add_callback(plt.close, fig)
        timer.start()
    plt.show()
    del anim
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        print("solenoid-monitor: --duration must be > 0", file=sys.stderr)
        return 2
    if args.period <= 0:
        print("solenoid-monitor: --period must be > 0", file=sys.stderr)
        return 2
    if args.plot_window <= 0:
        print("solenoid-monitor: --plot-window must be > 0", file=sys.stderr)
        return 2
    fields: list[str] = []
    if args.plot_save and not (args.plot and args.duration):
        print("solenoid-monitor: --plot-save needs --plot FIELD[,FIELD...] and --duration", file=sys.stderr)
        return 2
    if args.plot:
        try:
            fields = parse_plot_fields(args.plot)
            require("matplotlib", "--plot")
        except (ValueError, MissingExtraError) as err:
            print(f"solenoid-monitor: {err}", file=sys.stderr)
            return 2
    args.zenoh_connect_given = bool(args.zenoh_connect)
    args.zenoh_connect = args.zenoh_connect or ["tcp/127.0.0.1:7447"]
    import zenoh

    try:
        session = zenoh.open(zenoh_config(args))
    except Exception as err:  # zenoh.ZError with the reason (bad endpoint, bad file)
        print(f"solenoid-monitor: cannot open Zenoh session: {err}", file=sys.stderr)
        return 2
    mon = Monitor(session, args.prefix, history_s=args.plot_window if fields else 0.0)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    waiting = Waiting(mon, args)
    waiting.tick()
    live = not (args.plain or args.json or fields) and sys.stdout.isatty()
    if live and not available("rich"):
        print(
            "solenoid-monitor: the live table needs rich (pip install 'solenoid-service[monitor]'); "
            "printing plain lines",
            file=sys.stderr,
        )
        live = False
    try:
        if fields:
            return run_plot(mon, fields, args, deadline, waiting)
        if live:
            from rich.live import Live

            with Live(render_table(mon.rows(), waiting.line()), refresh_per_second=4) as lv:
                while deadline is None or time.monotonic() < deadline:
                    time.sleep(min(args.period, 0.25))
                    lv.update(render_table(mon.rows(), waiting.line()))
        else:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(args.period if deadline is None else max(0.0, min(args.period, deadline - time.monotonic())))
                waiting.tick()
                for r in mon.rows():
                    if args.json:
                        print(json.dumps(r), flush=True)
                    else:
                        print(
                            "  ".join(
                                f"{head}={fmt.format(r[k])}" for k, head, fmt in COLUMNS if k in r and r[k] is not None
                            ),
                            flush=True,
                        )
    except KeyboardInterrupt:
        pass
    finally:
        mon.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
