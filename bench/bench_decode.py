#!/usr/bin/env python3
"""SAMPLES decode throughput on one core: numpy batch decode vs per-frame decode vs cantools.

A benchmark, not a test: it reports frames/s and writes ``bench/results/decode.json``
(value, unit, git revision, CPU model), so a figure can always be traced to the code
and machine that produced it. The service decodes SAMPLES in batches; the target
for that path is > 50,000 frames/s (50 boards' worth at 20 kS/s, 1000 frames/s each).

    .venv/bin/python bench/bench_decode.py                    # full run
    .venv/bin/python bench/bench_decode.py --frames 200 --min-time-s 0.01 --output /tmp/d.json

``tests/protocol`` runs the tiny form so the script keeps working; it asserts no timing.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import cantools
import numpy as np

from solenoid_protocol import codec

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUTPUT = REPO / "bench" / "results" / "decode.json"
BATCH_TARGET_FRAMES_PER_S = 50_000.0


# One definition for every benchmark: the bench package's (read from .git, no git process).
from solenoid_bench.meta import cpu_model, git_revision, pin_to_one_core  # noqa: E402


def make_frames(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.integers(0, codec.ADC_CODE_MAX + 1, (n, codec.SAMPLES_PER_FRAME))
    i = rng.integers(0, codec.ADC_CODE_MAX + 1, (n, codec.SAMPLES_PER_FRAME))
    return codec.encode_samples_batch(
        np.arange(n) % 256, (np.arange(n) * codec.SAMPLES_PER_FRAME) % codec.SAMPLES_INDEX_MODULO, v, i
    )


def rate(fn, frames_per_call: int, min_time_s: float, repeats: int = 5) -> float:
    """Best frames/s over ``repeats`` runs, each calling ``fn`` until ``min_time_s`` has passed."""
    best = 0.0
    for _ in range(repeats):
        calls = 0
        t0 = time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time_s:
                break
        best = max(best, calls * frames_per_call / elapsed)
    return best


def run(frames: int, min_time_s: float) -> dict:
    cpu = pin_to_one_core()
    arr = make_frames(frames)
    payloads = [bytes(row) for row in arr]
    per_frame_n = min(frames, 5_000)
    cantools_n = min(frames, 2_000)
    dbc_msg = codec.load_dbc().get_message_by_name("SAMPLES")
    arb_id = codec.make_arbitration_id(codec.MessageType.SAMPLES, 1)

    def per_frame():
        for p in payloads[:per_frame_n]:
            codec.decode(arb_id, p)

    def per_frame_cantools():
        for p in payloads[:cantools_n]:
            dbc_msg.decode(p)

    results = [
        (
            "batch",
            f"decode_samples_batch, {frames} frames per call",
            rate(lambda: codec.decode_samples_batch(arr), frames, min_time_s),
        ),
        (
            "batch_bytes",
            f"decode_samples_batch of one bytes object, {frames} frames",
            rate(lambda: codec.decode_samples_batch(b"".join(payloads)), frames, min_time_s),
        ),
        ("per_frame", "codec.decode, one frame per call", rate(per_frame, per_frame_n, min_time_s)),
        (
            "per_frame_cantools",
            "cantools Message.decode, one frame per call",
            rate(per_frame_cantools, cantools_n, min_time_s),
        ),
    ]
    return {
        "benchmark": "samples_decode",
        "git_rev": git_revision(),
        "cpu_model": cpu_model(),
        "cpu_pinned": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cantools": cantools.__version__,
        "frames": frames,
        "min_time_s": min_time_s,
        "target": {"name": "batch", "value": BATCH_TARGET_FRAMES_PER_S, "unit": "frames/s"},
        "results": [{"name": n, "description": d, "value": round(v, 1), "unit": "frames/s"} for n, d, v in results],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="SAMPLES decode throughput (frames/s) on one core.")
    parser.add_argument("--frames", type=int, default=10_000, help="frames per batch (default 10000)")
    parser.add_argument("--min-time-s", type=float, default=0.5, help="time per measurement (default 0.5 s)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help=f"JSON output (default {DEFAULT_OUTPUT})")
    args = parser.parse_args(argv)
    if args.frames < 1 or not args.min_time_s > 0:
        parser.error("--frames must be >= 1 and --min-time-s > 0")
    report = run(args.frames, args.min_time_s)
    print(f"SAMPLES decode on one core of {report['cpu_model']} (rev {report['git_rev'][:12]})")
    print(f"{'path':<20} {'frames/s':>14}  description")
    for r in report["results"]:
        print(f"{r['name']:<20} {r['value']:>14,.0f}  {r['description']}")
    batch = report["results"][0]["value"]
    verdict = "meets" if batch > BATCH_TARGET_FRAMES_PER_S else "MISSES"
    print(f"batch {verdict} the {BATCH_TARGET_FRAMES_PER_S:,.0f} frames/s target")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
