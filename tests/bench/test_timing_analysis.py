"""The bench's timing analyses on synthetic records with known answers: sender lateness against
the ideal schedule, and the bilateral loop's command -> CAN and CAN -> coil-current stages."""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_bench.analysis import frames_send_jitter_ms, send_jitter_s
from solenoid_bench.bilateral import can_to_current_onset_ms, command_to_can_ms, set_drive_frames
from solenoid_protocol import MessageType, codec

FS_HZ = 20000.0
SPF = codec.SAMPLES_PER_FRAME


def test_send_jitter_is_the_lateness_beyond_the_best_frame():
    # frames of 20 samples, due at (last index + 1) / fs after an unknown origin (here 123.4 s)
    k_last = np.arange(10) * SPF + SPF - 1
    late_s = np.array([0.0, 3e-4, 0.0, 1e-3, 5e-5, 0.0, 0.0, 2e-4, 0.0, 0.0])
    sent_ns = ((123.4 + (k_last + 1) / FS_HZ + late_s) * 1e9).astype(np.int64)
    got = send_jitter_s(k_last, sent_ns, FS_HZ)
    np.testing.assert_allclose(got, late_s, atol=2e-9)  # ns rounding of sent_ns


def test_send_jitter_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        send_jitter_s(np.arange(3), np.arange(4), FS_HZ)
    with pytest.raises(ValueError, match="fs_hz"):
        send_jitter_s(np.arange(3), np.arange(3), 0.0)


def test_frames_send_jitter_reads_samples_frames_of_one_node():
    n = 200
    idx = (np.arange(n) * SPF + 7) % codec.SAMPLES_INDEX_MODULO
    enc = codec.encode_samples_batch(np.arange(n) & 0xFF, idx, np.zeros((n, SPF), int), np.zeros((n, SPF), int))
    late_s = np.where(np.arange(n) % 50 == 0, 2e-3, 0.0)  # every 50th frame 2 ms late
    t_ns = (1.7e9 + (idx + SPF) / FS_HZ + late_s) * 1e9
    arb = codec.make_arbitration_id(MessageType.SAMPLES, 3)
    other = codec.make_arbitration_id(MessageType.SAMPLES, 4)
    frames = [(arb, row.tobytes(), int(t)) for row, t in zip(enc, t_ns)]
    frames.append((other, enc[0].tobytes(), int(t_ns[0] + 5e7)))  # another node's: left out
    q = frames_send_jitter_ms(frames, FS_HZ, node=3)
    assert q["frames"] == n
    assert q["p50"] == pytest.approx(0.0, abs=1e-3)
    assert q["max"] == pytest.approx(2.0, abs=1e-3)


def _set_drive(node: int, current_a: float) -> tuple[int, bytes]:
    arb, data = codec.encode(
        codec.SetDrive(drive_mode=int(codec.DriveMode.CURRENT), current_setpoint_a=current_a), node
    )
    return arb, bytes(data)


def test_command_to_can_takes_the_newest_put_before_each_frame():
    # puts at 0, 1, 2 ms for sn1; frames 0.3 ms after the 2nd and 3rd put (the 1st was coalesced)
    puts = [(0, "sn1"), (1_000_000, "sn1"), (2_000_000, "sn1"), (1_500_000, "sn2")]
    timed = [(*_set_drive(1, 0.01), 1_300_000), (*_set_drive(1, 0.02), 2_300_000), (*_set_drive(2, 0.0), 1_600_000)]
    frames = set_drive_frames(timed, {1: "sn1", 2: "sn2"})
    assert frames["sn1"][:, 1] == pytest.approx([0.01, 0.02], abs=1e-4)  # decoded setpoints
    got = np.sort(command_to_can_ms(puts, frames))
    np.testing.assert_allclose(got, [0.1, 0.3, 0.3], atol=1e-9)


def test_can_to_current_onset_recovers_a_known_dead_time():
    # A setpoint changing every 1 ms (as the loop commands it), applied DEAD_S after each frame
    # arrives; the coil current follows through a first-order lag (tau 2 ms), and the board's
    # phase-locked excitation rides on it (5 mA at 1 kHz, 20 samples a period).
    rng = np.random.default_rng(3)
    dead_s, tau_s, n = 0.4e-3, 2e-3, int(2.0 * FS_HZ)
    t_ns = (np.arange(n) * 1e9 / FS_HZ).astype(np.int64) + 10**15
    t_can = t_ns[0] + np.arange(1, 1999) * 1_000_000 + 13_000  # frames, 13 us off the sample grid
    sp = 0.05 + 0.01 * np.cumsum(rng.normal(size=t_can.size)) / 10
    applied = sp[np.clip(np.searchsorted(t_can + dead_s * 1e9, t_ns, side="right") - 1, 0, None)]
    i = np.empty(n)
    i[0] = sp[0]
    a = 1.0 / (FS_HZ * tau_s)
    for m in range(1, n):
        i[m] = i[m - 1] + a * (applied[m - 1] - i[m - 1])
    i += 5e-3 * np.sin(2 * np.pi * 1000.0 * np.arange(n) / FS_HZ)
    frames = np.column_stack([t_can.astype(np.float64), sp])
    got = can_to_current_onset_ms(frames, {"t_ns": t_ns, "current_a": i}, fs_hz=FS_HZ, carrier_samples=20)
    assert got.size >= 6  # 0.25 s windows over 2 s
    # the onset within one sample (50 us) of the dead time, in every window
    np.testing.assert_allclose(got, dead_s * 1e3, atol=0.051)
