"""The controller on host C, as a process: solenoid_client driven by JSON lines on stdin.

A test cannot put its own Zenoh session into another network namespace (Zenoh's threads would
not follow), so the controller runs where a real one would, in its host's namespace, and the
test talks to it: one JSON request per line on stdin, one JSON answer per line on stdout
(``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``). Log lines go to stderr.

From the start it follows every board by liveliness (``Client.on_board``) and records, per board,
each STATE's arrival time (``time.time_ns()`` on this host; every namespace shares the machine's
CLOCK_REALTIME, so the test compares them with its own) and its ``t_ns``. Requests:

- ``{"op": "boards", "n": 8, "timeout_s": 20}``: wait until ``n`` boards are online; their names
  and the seconds since this process started.
- ``{"op": "info", "board": "sn100001"}``: the service's record (serial, node, channel).
- ``{"op": "stats", "since_ns": t, "until_ns": u}``: per board, STATE arrivals in [t, u): count,
  first and last arrival, the longest gap between arrivals (from t), records missing by ``seq``
  between the first and the last, latency p50/p99 (arrival - t_ns).
- ``{"op": "arrivals", "board": ..., "since_ns": t, "until_ns": u}``: the raw (t_ns, arrival) pairs.
- ``{"op": "command", "board": ..., "verb": "current", "fields": {...}}``: the reply, or the refusal.
- ``{"op": "hold", "board": ..., "current_a": 0.05}``, ``{"op": "release", "board": ...}``: a held
  drive (``Board.hold_current``) and, on release, whether it had stopped by itself and why.
- ``{"op": "events"}``: every online/offline change seen, with its time.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from array import array

import numpy as np

import solenoid_client as sc

log = logging.getLogger("agent")
T0_NS = time.time_ns()


class Recorder:
    def __init__(self, client: sc.Client) -> None:
        self.client = client
        self.lock = threading.Lock()
        self.arrival: dict[str, array] = {}
        self.t_ns: dict[str, array] = {}
        self.seq: dict[str, array] = {}
        self.events: list[tuple[int, str, bool]] = []
        self.subs: list = []
        self.drives: dict[str, sc.Drive] = {}
        self._new: queue.Queue = queue.Queue()
        threading.Thread(target=self._subscribe, name="subscribe", daemon=True).start()
        client.on_board(self.on_board)

    def on_board(self, name: str, online: bool) -> None:
        with self.lock:
            self.events.append((time.time_ns(), name, online))
            if name not in self.arrival:
                self.arrival[name], self.t_ns[name], self.seq[name] = array("q"), array("q"), array("q")
                self._new.put(name)

    def _subscribe(self) -> None:
        # Declared here, not in the liveliness callback: that runs on a Zenoh thread, which should
        # not wait on Zenoh. One callback per board for the process's life: it survives the board
        # going offline and coming back (solenoid_client's docs).
        while True:
            name = self._new.get()
            self.subs.append(self.client.board(name).on_state(lambda s, n=name: self.on_state(n, s)))

    def on_state(self, name: str, s: sc.State) -> None:
        now = time.time_ns()
        with self.lock:
            self.arrival[name].append(now)
            self.t_ns[name].append(s.t_ns)
            self.seq[name].append(s.seq)

    def stats(self, since_ns: int, until_ns: int | None) -> dict:
        out = {}
        with self.lock:
            names = list(self.arrival)
            data = {
                n: (
                    np.frombuffer(self.arrival[n], dtype=np.int64).copy(),
                    np.frombuffer(self.t_ns[n], dtype=np.int64).copy(),
                    np.frombuffer(self.seq[n], dtype=np.int64).copy(),
                )
                for n in names
            }
        for n, (arr, tns, seq) in data.items():
            sel = (arr >= since_ns) & (arr < (until_ns if until_ns is not None else np.iinfo(np.int64).max))
            a, t = arr[sel], tns[sel]
            if a.size == 0:
                out[n] = {"count": 0}
                continue
            gaps = np.diff(np.concatenate([[since_ns], a]))
            lat_s = (a - t) / 1e9
            # Records the service numbered but C never got, between the first and the last C got
            # (seq is per board and 32-bit: a wrap needs 2**32 records, not within a test)
            sq = seq[sel]
            lost = int(max(0, sq.max() - sq.min() + 1 - np.unique(sq).size))
            out[n] = {
                "count": int(a.size),
                "first_ns": int(a[0]),
                "last_ns": int(a[-1]),
                "max_gap_s": float(gaps.max() / 1e9),
                "lost": lost,
                "latency_p50_s": float(np.percentile(lat_s, 50)),
                "latency_p99_s": float(np.percentile(lat_s, 99)),
            }
        return out


def handle(rec: Recorder, req: dict) -> dict:
    op = req.get("op")
    c = rec.client
    if op == "boards":
        n, timeout_s = int(req["n"]), float(req.get("timeout_s", 20.0))
        deadline = time.monotonic() + timeout_s
        while len(c.boards) < n and time.monotonic() < deadline:
            time.sleep(0.01)  # Client has no "wait for n boards"; poll its set
        return {
            "ok": len(c.boards) >= n,
            "boards": list(c.boards),
            "since_start_s": (time.time_ns() - T0_NS) / 1e9,
            **({} if len(c.boards) >= n else {"error": f"{len(c.boards)} of {n} boards online"}),
        }
    if op == "info":
        info = c.board(req["board"]).info(timeout_s=float(req.get("timeout_s", 15.0)))
        return {"ok": True, "serial": info.serial_number, "node": info.node, "channel": info.channel}
    if op == "stats":
        return {"ok": True, "boards": rec.stats(int(req.get("since_ns", 0)), req.get("until_ns"))}
    if op == "arrivals":
        # Raw pairs for one board, so two controllers' arrivals of the same record can be compared.
        with rec.lock:
            arr = np.frombuffer(rec.arrival[req["board"]], dtype=np.int64).copy()
            tns = np.frombuffer(rec.t_ns[req["board"]], dtype=np.int64).copy()
        sel = (arr >= int(req["since_ns"])) & (arr < int(req["until_ns"]))
        return {"ok": True, "t_ns": tns[sel].tolist(), "arrival_ns": arr[sel].tolist()}
    if op == "command":
        reply = c.board(req["board"]).command(
            req["verb"], req.get("fields"), timeout_s=float(req.get("timeout_s", 15.0))
        )
        return {"ok": True, "sent": list(reply.sent) if reply else []}
    if op == "hold":
        # Keep a board's drive commanded (re-sent every 0.1 s) until "release", as a controller does.
        drive = c.board(req["board"]).hold_current(float(req["current_a"]))
        drive.__enter__()
        rec.drives[req["board"]] = drive
        return {"ok": True}
    if op == "release":
        drive = rec.drives.pop(req["board"])
        stopped_by = drive.error
        try:
            drive.__exit__(None, None, None)
        except sc.ClientError as err:  # the drive had stopped by itself (board offline): say why
            stopped_by = stopped_by or err
        return {
            "ok": True,
            "resends": drive.resends,
            "stopped_by": None if stopped_by is None else f"{type(stopped_by).__name__}: {stopped_by}",
        }
    if op == "events":
        with rec.lock:
            return {"ok": True, "events": [list(e) for e in rec.events]}
    return {"ok": False, "error": f"unknown op {op!r}"}


def main(config_path: str) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s")
    with sc.Client(config=config_path, query_timeout_s=5.0) as client:
        rec = Recorder(client)
        print(json.dumps({"ok": True, "ready": True}), flush=True)
        for line in sys.stdin:
            if not line.strip():
                continue
            try:
                ans = handle(rec, json.loads(line))
            except sc.ClientError as err:  # a refusal or no answer is a result the test checks
                ans = {"ok": False, "error": f"{type(err).__name__}: {err}"}
            except (KeyError, ValueError, TypeError) as err:
                ans = {"ok": False, "error": f"bad request {line.strip()!r}: {err}"}
            print(json.dumps(ans), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
