"""``solenoid-service replay FILE``: the live pipeline, offline, on a CAN recording.

Any format python-can's :class:`can.LogReader` reads by suffix (``.blf``, ``.asc``,
candump ``.log``, ``.csv``, ``.trc`` ...) is replayed as fast as possible through the
same :class:`~solenoid_service.runtime.frames.FrameProcessor` the daemon uses, with the
recorded timestamps standing in for arrival times. The estimates are written as
NumPy ``.npz`` (fields of ``payloads.STATE_DTYPE`` per board, prefixed
``<board>/``) or CSV (one row per estimate with a ``board`` column), with a PNG
plot beside the file, and can also be published on Zenoh (``--publish``).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import can
import numpy as np

from solenoid_protocol.payloads import STATE_DTYPE, decode_states, encode_state

from ..errors import ServiceError
from ..extras import require
from ..runtime.frames import FrameProcessor

log = logging.getLogger("solenoid_service")

BATCH = 256  # frames per processing batch (the pipeline's result does not depend on it)


def _channel_index(msg: can.Message, n_channels: int) -> int:
    ch = msg.channel
    try:
        idx = int(ch)
    except (TypeError, ValueError):
        return 0
    return idx if 0 <= idx < n_channels else 0


def replay_file(cfg, path: str | Path, on_states=None) -> dict[str, np.ndarray]:
    """Run the pipeline on a recording; returns ``{board: structured array of STATE v1}``."""
    from ..runtime.pipeline import make_pipeline

    proc = FrameProcessor(cfg, lambda idx, node, msg: False, make_pipeline, trust_timestamps=True)
    per_board: dict[str, list[bytes]] = {}
    batch: dict[int, list[can.Message]] = {}
    n = 0

    def flush(idx: int) -> None:
        msgs = batch.pop(idx, [])
        if not msgs:
            return
        for sess, states in proc.process(idx, msgs, int(msgs[-1].timestamp * 1e9)):
            per_board.setdefault(sess.name, []).extend(encode_state(s) for s in states)
            if on_states is not None:
                on_states(sess, states)

    try:
        # ASC keeps times relative to a header date; ask for absolute ones like the other formats.
        kwargs = {"relative_timestamp": False} if str(path).lower().endswith(".asc") else {}
        reader = can.LogReader(str(path), **kwargs)
    except (ValueError, OSError) as err:
        raise OSError(f"cannot read recording {path}: {err}") from err
    with reader:
        for msg in reader:
            idx = _channel_index(msg, len(cfg.can))
            lst = batch.setdefault(idx, [])
            lst.append(msg)
            n += 1
            if len(lst) >= BATCH:
                flush(idx)
        for idx in list(batch):
            flush(idx)
    log.info(
        "replayed %d frames from %s: %s",
        n,
        path,
        ", ".join(f"{b}: {len(v)} estimates" for b, v in per_board.items()) or "no estimates",
    )
    return {b: decode_states(v) for b, v in per_board.items()}


def write_estimates(results: dict[str, np.ndarray], out: Path) -> list[Path]:
    """Write ``.npz`` or ``.csv`` plus ``<stem>.png``; returns the files written."""
    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    if out.suffix == ".npz":
        arrays = {
            f"{b}/{f}": a[f]
            for b, a in results.items()
            for f in STATE_DTYPE.names
            if not f.startswith("reserved") and f != "version"
        }
        np.savez(out, **arrays)
    elif out.suffix == ".csv":
        fields = [f for f in STATE_DTYPE.names if not f.startswith("reserved") and f != "version"]
        with out.open("w") as fh:
            fh.write("board," + ",".join(fields) + "\n")
            for b, a in results.items():
                for row in a:
                    fh.write(b + "," + ",".join(repr(row[f].item()) for f in fields) + "\n")
    else:
        raise ValueError(f"--out must end in .npz or .csv, got {out.name!r}")
    written.append(out)
    png = out.with_suffix(".png")
    plot_estimates(results, png)
    written.append(png)
    return written


def plot_estimates(results: dict[str, np.ndarray], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for b, a in results.items():
        if a.size == 0:
            continue
        t = (a["t_ns"] - a["t_ns"][0]) / 1e9
        v = (a["flags"] & 1).astype(bool)
        ax[0].plot(t[v], a["position_m"][v] * 1e3, lw=0.8, label=b)
        ax[1].plot(t[v], a["force_ext_n"][v] * 1e3, lw=0.8, label=b)
        ax[2].plot(t, a["inductance_h"] * 1e3, lw=0.8, label=b)
    ax[0].set_ylabel("position [mm]")
    ax[1].set_ylabel("external force [mN]")
    ax[2].set_ylabel("inductance [mH]")
    ax[2].set_xlabel("time [s]")
    ax[0].legend(loc="best")
    fig.suptitle("solenoid-service replay")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def replay_main(cfg, args) -> int:
    if args.out:
        try:
            require("matplotlib", "the PNG written with --out")  # before the replay, not after it
        except ServiceError as err:
            print(f"solenoid-service: {err}", file=sys.stderr)
            return 2
    publish = None
    session = None
    if args.publish:
        import zenoh

        from ..runtime.zenoh_io import BoardChannel

        session = zenoh.open(cfg.zenoh.to_zenoh())
        channels: dict[str, BoardChannel] = {}

        def publish(sess, states):
            ch = channels.get(sess.name) or channels.setdefault(sess.name, BoardChannel(session, cfg.prefix, sess.name))
            for s in states:
                ch.publish_state(encode_state(s))

    try:
        results = replay_file(cfg, args.file, on_states=publish)
    except OSError as err:
        print(f"solenoid-service: {err}", file=sys.stderr)
        return 2
    finally:
        if session is not None:
            session.close()
    if not results:
        print(f"solenoid-service: no estimates in {args.file} (no INFO record or no SAMPLES?)", file=sys.stderr)
        return 1
    if args.out:
        try:
            for p in write_estimates(results, Path(args.out)):
                print(f"wrote {p}")
        except ValueError as err:
            print(f"solenoid-service: {err}", file=sys.stderr)
            return 2
    else:
        for b, a in results.items():
            v = (a["flags"] & 1).astype(bool)
            print(f"{b}: {a.size} estimates, {int(v.sum())} valid")
    return 0
