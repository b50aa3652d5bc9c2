"""Ingest under a bad or hostile bus (issue 14, part 4): random SAMPLES payloads, replayed and
reordered frames, STATUS with random boot_ids, a second board on the same node id, random
identifiers. Each at 5 frames per frame of the real board (5 kframes/s against its 1 kframe/s).

Fast and deterministic: the real board (FakeBoard) and the attacker write frames with given
arrival times, and the service's bus-independent core (FrameProcessor, the one the daemon and
replay use) processes them. The reference is the same board's stream processed without the
attack: an estimate under attack is right when it equals the clean run's at the same sample
index, so nothing here depends on the fake board sharing the estimator's model.
"""

from __future__ import annotations

import random

import can
import pytest

from solenoid_protocol import BoardState, MessageType, Status, encode
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import parse_config
from solenoid_service.estimate.stream import CONFLICT, GAP, IMPLAUSIBLE, OK, RESET, SampleTracker
from solenoid_service.runtime import frames as frames_mod
from solenoid_service.runtime.frames import FrameProcessor
from solenoid_service.runtime.pipeline import make_pipeline

from .fakeboard import FakeBoard

pytestmark = pytest.mark.slow  # slow throughout (a ~3 s+ module fixture or every test): not in test-fast

T0 = 1_797_000_000.0  # s, arrival time of the first frame
N_FRAMES = 2500  # 2.5 s of the real board at 1 kframe/s (longer than the 2 s reorder window)
ATTACK_RATIO = 5  # attacker frames per real frame: 5 kframes/s
STATUS_ID = int(MessageType.STATUS) | 1
WRONG_M = 1e-6  # a VALID estimate further than this from the clean run's is wrong (1 µm)


class Collector:
    """A stand-in bus for FakeBoard: keeps what the board sends."""

    def __init__(self):
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None


def fd(arb: int, data: bytes, t: float) -> can.Message:
    return can.Message(
        arbitration_id=arb, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False, timestamp=t
    )


def board_stream(
    n_frames=N_FRAMES, node=1, serial=4242, boot_id=7, x_m=0.003, t_start=T0, k0=0, offset_s=0.0003
) -> list[can.Message]:
    """STATUS + INFO, then SAMPLES at 1 kframe/s with STATUS every 100 frames."""
    col = Collector()
    b = FakeBoard(col, node=node, serial=serial, boot_id=boot_id, x_m=x_m)
    b.k = k0
    out = []

    def take(t):
        for m in col.sent:
            m.timestamp = t
            out.append(m)
        col.sent.clear()

    b.status()
    b.info()
    take(t_start)
    for f in range(n_frames):
        if f % 100 == 0:
            b.status()
        b.frames(1)
        take(t_start + 0.001 * (f + 1) + offset_s)
    return out


def merge(*streams: list[can.Message]) -> list[can.Message]:
    return sorted((m for s in streams for m in s), key=lambda m: m.timestamp)


def run(msgs: list[can.Message], batch=16, sent=None, now_hook=None):
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "x"}]})
    sent = [] if sent is None else sent
    proc = FrameProcessor(
        cfg, lambda idx, node, msg: sent.append((node, msg)) or True, make_pipeline, trust_timestamps=True
    )
    states = {}
    for i in range(0, len(msgs), batch):
        chunk = msgs[i : i + batch]
        for sess, st in proc.process(0, chunk, int(chunk[-1].timestamp * 1e9)):
            states.setdefault(sess.name, []).extend(st)
        if now_hook is not None:
            now_hook(proc, int(chunk[-1].timestamp * 1e9))
    return proc, states


@pytest.fixture(scope="module")
def clean():
    proc, states = run(board_stream())
    valid = {s.sample_index: s.position_m for s in states["sn4242"] if s.valid}
    assert len(valid) > 0.9 * N_FRAMES  # the reference itself: nearly one VALID estimate per frame
    return valid


def score(states, clean_valid):
    """(share of the clean run's VALID estimates kept, VALID estimates that are wrong)."""
    got = {s.sample_index: s.position_m for s in states if s.valid}
    kept = sum(1 for k in clean_valid if k in got and abs(got[k] - clean_valid[k]) <= WRONG_M)
    wrong = sum(1 for k, x in got.items() if k not in clean_valid or abs(x - clean_valid[k]) > WRONG_M)
    return kept / len(clean_valid), wrong


def attack_times(rng, n=N_FRAMES * ATTACK_RATIO):
    return sorted(T0 + 0.0001 + rng.uniform(0, 0.001 * N_FRAMES) for _ in range(n))


# ------------------------------------------------------------------ the tracker alone
def test_one_random_index_is_neither_a_reset_nor_a_huge_gap():
    tr = SampleTracker()
    t = 10**18
    for f in range(10):
        tr.classify(f, 20 * f, t + f * 1_000_000)
    # A corrupt frame 5,000,000 samples ahead (the old code counted 250,000 lost frames), then one behind.
    assert tr.classify(77, 5_000_000, t + 10_000_000)[0] == IMPLAUSIBLE
    assert tr.classify(78, 9_000_000, t + 10_100_000)[0] == IMPLAUSIBLE
    assert tr.classify(10, 200, t + 10_200_000)[0] == OK
    c = tr.counters
    assert (c.lost_frames, c.gaps, c.resets, c.implausible_frames) == (0, 0, 0, 2)


def test_a_gap_is_bounded_by_elapsed_time_and_seq():
    tr = SampleTracker(fs_hz=20_000.0)
    t = 10**18
    tr.classify(0, 0, t)
    # 4 frames lost in 5 ms: plausible (seq advanced by 5); 400 frames "lost" in 1 ms: not.
    assert tr.classify(5, 100, t + 5_000_000)[0] == GAP
    assert tr.counters.lost_frames == 4
    assert tr.classify(150, 100 + 20 * 401, t + 6_000_000)[0] == IMPLAUSIBLE
    assert tr.classify(99, 120 + 20 * 3, t + 6_100_000)[0] == IMPLAUSIBLE  # seq does not agree
    assert tr.counters.lost_frames == 4 and tr.counters.gaps == 1


def test_a_reset_needs_three_consistent_frames_after_the_stream_stops():
    tr = SampleTracker()
    t = 10**18
    for f in range(5):
        tr.classify(f, 1_000_000 + 20 * f, t + f * 1_000_000)
    verdicts = [tr.classify(f, 20 * f, t + (10 + f) * 1_000_000)[0] for f in range(4)]
    assert verdicts == [IMPLAUSIBLE, IMPLAUSIBLE, RESET, OK]
    assert tr.counters.resets == 1 and tr.counters.implausible_frames == 0  # the run was the restart


def test_two_interleaved_streams_are_a_conflict_and_the_first_is_kept():
    tr = SampleTracker()
    t = 10**18
    verdicts = []
    for f in range(12):
        verdicts.append(tr.classify(f, 20 * f, t + f * 1_000_000)[0])
        verdicts.append(tr.classify(100 + f, 500_000 + 20 * f, t + f * 1_000_000 + 500_000)[0])
    assert verdicts[0::2] == ["first"] + [OK] * 11  # the first stream is never given up
    assert CONFLICT in verdicts[1::2] and RESET not in verdicts
    assert tr.counters.interleavings >= 3


# ------------------------------------------------------------------ attacks on the service core
def test_random_samples_payloads(clean):
    rng = random.Random(1)
    attack = [fd(0x201, rng.randbytes(64), t) for t in attack_times(rng)]
    proc, states = run(merge(board_stream(), attack))
    kept, wrong = score(states["sn4242"], clean)
    t = proc.sessions[(0, 1)].tracker.counters
    assert kept >= 0.95 and wrong == 0
    # Counters count events: 15,000 corrupt frames cannot add more than 15,000 to anything.
    assert t.resets == 0 and t.lost_frames == 0 and t.gaps == 0
    assert 0.9 * len(attack) <= t.implausible_frames + t.duplicates + t.late <= len(attack)


def test_replayed_and_reordered_frames(clean):
    rng = random.Random(2)
    honest = board_stream()
    samples = [m for m in honest if m.arbitration_id == 0x201]
    attack = []
    for t in attack_times(rng):
        # Replay a frame already on the bus: recent (reordered), up to 3 s old, or a run of 2 in order.
        past = [m for m in samples[: int((t - T0) * 1000)]]
        if not past:
            continue
        i = rng.randrange(len(past))
        for m in past[i : i + rng.choice((1, 1, 2))]:
            attack.append(fd(m.arbitration_id, bytes(m.data), t))
    proc, states = run(merge(honest, attack))
    kept, wrong = score(states["sn4242"], clean)
    t = proc.sessions[(0, 1)].tracker.counters
    assert kept >= 0.95 and wrong == 0
    assert t.resets == 0 and t.lost_frames == 0


def test_status_with_random_boot_id(clean):
    rng = random.Random(3)
    attack = []
    for t in attack_times(rng):
        st = Status(
            1,
            int(BoardState.STREAMING),
            1,
            0,
            2.0,
            0.0,
            3.0,
            1000,
            20000,
            25.0,
            0,
            0,
            0,
            0,
            rng.randrange(256),
            rng.randrange(1 << 32),
            500,
            0,
        )
        arb, data = encode(st, 1)
        attack.append(fd(arb, bytes(data), t))
    sent = []
    proc, states = run(merge(board_stream(), attack), sent=sent)
    kept, wrong = score(states["sn4242"], clean)
    sess = proc.sessions[(0, 1)]
    assert kept >= 0.95 and wrong == 0
    assert sess.tracker.counters.resets == 0
    assert sess.counters.boot_id_flaps > 0.9 * len(attack) * 255 / 256
    # No reset was believed, so INFO was asked for once, not once per random boot_id.
    assert sum(1 for _, m in sent if type(m).__name__ == "RequestInfo") == 1


def test_second_board_on_the_same_node_id_is_flagged_not_mixed(clean):
    real = board_stream()
    # Another board (other serial, boot_id, position, index) joins node 1 after 1 s and answers too.
    other = board_stream(
        n_frames=N_FRAMES - 1000, serial=5151, boot_id=99, x_m=0.001, t_start=T0 + 1.0, k0=7_000_000, offset_s=0.0007
    )
    proc, states = run(merge(real, other))
    assert set(states) == {"sn4242"}  # the session kept its name
    sess = proc.sessions[(0, 1)]
    h = sess.health()
    assert h["board"] == "sn4242" and "node_conflict" in h["faults"] and h["node_conflict"]["active"]
    assert set(h["node_conflict"]["serials"]) == {4242, 5151}
    assert set(h["node_conflict"]["boot_ids"]) == {7, 99}
    est = states["sn4242"]
    detected = min(s.sample_index for s in est if s.flags & StateFlags.ID_CONFLICT)
    # Detected within 50 ms of the second board's first frame (1 s = 20,000 samples in).
    assert detected - 20_000 < 1_000
    after = [s for s in est if s.sample_index >= detected]
    assert after and not any(s.valid for s in after)
    # Before the conflict, and while it lasts, nothing VALID is the other board's or a mix.
    _, wrong = score(est, clean)
    assert wrong == 0


def test_conflict_ends_when_the_second_board_leaves(clean):
    real = board_stream()
    other = board_stream(
        n_frames=200, serial=5151, boot_id=99, x_m=0.001, t_start=T0 + 0.1, k0=7_000_000, offset_s=0.0007
    )
    # The other board's last frame is at 0.3 s; the conflict holds 2 s past the last evidence, and
    # then the service asks INFO again: the real board's answer (here at 2.35 s) ends it.
    sent = []
    proc, states = run(merge(real, other, board_info(t=T0 + 2.35)), sent=sent)
    est = states["sn4242"]
    assert sum(1 for _, m in sent if type(m).__name__ == "RequestInfo") == 2
    late = [s for s in est if s.sample_index > 20 * 2400]
    assert late and all(s.valid for s in late)
    assert not proc.sessions[(0, 1)].health()["node_conflict"]["active"]


def test_after_a_collision_the_session_keeps_the_serial_that_kept_streaming(clean):
    """The twin boots on node 1 while the real board streams: its first STATUS frames come in a
    burst (booting, then idle), it answers INFO, and it leaves. A burst of two progressing STATUS
    was taken for a reset of the real board, and the twin's INFO then renamed the session: the real
    board's estimates went out VALID under the twin's name."""
    real = board_stream()
    col = Collector()
    twin = FakeBoard(col, node=1, serial=5151, boot_id=99, x_m=0.001)
    twin.k = 7_000_000
    twin_msgs = []
    for t in (0.2, 0.202, 0.3, 0.4):
        twin.status()
        twin_msgs += [fd(m.arbitration_id, bytes(m.data), T0 + t) for m in col.sent]
        col.sent.clear()
    twin.info()
    twin_msgs += [fd(m.arbitration_id, bytes(m.data), T0 + 0.203) for m in col.sent]
    proc, states = run(merge(real, twin_msgs, board_info(t=T0 + 0.204), board_info(t=T0 + 2.44)))
    sess = proc.sessions[(0, 1)]
    assert set(states) == {"sn4242"} and sess.serial == 4242
    assert sess.tracker.counters.resets == 0
    assert sess.health()["node_conflict"]["events"] > 0
    kept, wrong = score(states["sn4242"], clean)
    assert wrong == 0
    late = [s for s in states["sn4242"] if s.sample_index > 20 * 2460]
    assert late and all(s.valid for s in late)


def board_info(serial=4242, t=T0) -> list[can.Message]:
    """The INFO pages a board with ``serial`` sends when asked, arriving at ``t``."""
    col = Collector()
    FakeBoard(col, node=1, serial=serial).info()
    return [fd(m.arbitration_id, bytes(m.data), t) for m in col.sent]


def test_random_identifiers_do_not_make_lasting_sessions(clean):
    rng = random.Random(4)
    attack = []
    for t in attack_times(rng):
        arb = rng.randrange(0x800)
        if arb & 0x1F == 1:
            arb ^= 0x1E  # node 1 is the real board's: random frames on it are the other tests'
        attack.append(fd(arb, rng.randbytes(rng.choice((8, 16, 32, 64))), t))
    sent = []
    pending_seen = []

    def hook(proc, now_ns):
        proc.expire(now_ns)
        pending_seen.append(proc.pending_sessions())

    # Longer than the expiry: the attack goes on past 10 s.
    msgs = merge(board_stream(), attack)
    extra = [fd(m.arbitration_id, bytes(m.data), m.timestamp + 9.0) for m in attack]
    proc, states = run(msgs + extra, sent=sent, now_hook=hook)
    kept, wrong = score(states["sn4242"], clean)
    assert kept >= 0.95 and wrong == 0
    assert max(pending_seen) <= frames_mod.MAX_PENDING_SESSIONS
    assert proc.channel_stats[0].expired_sessions > 0 and proc.channel_stats[0].unclaimed_frames > 0
    # Back-off: over 12 s a node id that never answers is asked at 0, 0.5, 1.5, 3.5, 7.5 s, and its
    # expiry carries the back-off over; at a fixed 0.5 s it would be asked 24 times.
    per_node = {}
    for node, m in sent:
        if type(m).__name__ == "RequestInfo" and node != 1:
            per_node[node] = per_node.get(node, 0) + 1
    assert per_node and max(per_node.values()) <= 6


def test_replayed_status_with_random_boot_id(clean):
    """The fault suite's attacker: one captured STATUS (its sample_counter, its heartbeat_seq) sent
    again and again with a random boot_id. Two in a row share a boot_id once in 256, so "two STATUS
    frames" alone confirmed ~20 resets/s; a new boot must also progress (heartbeat_seq and
    sample_counter advance) while the old stream is quiet."""
    rng = random.Random(5)
    captured = next(m for m in board_stream(n_frames=300) if m.arbitration_id == STATUS_ID and m.timestamp > T0 + 0.15)
    attack = []
    for t in attack_times(rng):
        data = bytearray(captured.data)
        data[23] = rng.randrange(256)  # boot_id (solenoid_v1.dbc), as bench/faults.py's attacker does
        attack.append(fd(captured.arbitration_id, bytes(data), t))
    sent = []
    proc, states = run(merge(board_stream(), attack), sent=sent)
    kept, wrong = score(states["sn4242"], clean)
    sess = proc.sessions[(0, 1)]
    assert sess.tracker.counters.resets == 0
    assert kept >= 0.95 and wrong == 0
    h = sess.health()["stream"]
    assert h["implausible_status"] > 0.9 * len(attack) and h["boot_id_flaps"] <= h["implausible_status"]
    assert sum(1 for _, m in sent if type(m).__name__ == "RequestInfo") == 1


def test_a_real_reboot_under_the_status_flood_is_confirmed_within_its_bound():
    """The board really reboots at 1 s (new boot_id, heartbeat_seq and sample index from 0) while
    the replayed-STATUS flood goes on: the reset is confirmed on the new boot's second STATUS, at
    most one heartbeat (100 ms) after its first (PROTOCOL.md 4.1)."""
    rng = random.Random(6)
    before = board_stream(n_frames=1000)
    col = Collector()
    b = FakeBoard(col, node=1, serial=4242, boot_id=8)
    after = []
    for f in range(1000):
        if f % 100 == 0:
            b.status()
        b.frames(1)
        after += [fd(m.arbitration_id, bytes(m.data), T0 + 1.05 + 0.001 * f) for m in col.sent]
        col.sent.clear()
    captured = next(m for m in before if m.arbitration_id == STATUS_ID and m.timestamp > T0 + 0.15)
    attack = []
    for t in attack_times(rng):
        data = bytearray(captured.data)
        data[23] = rng.randrange(256)
        attack.append(fd(captured.arbitration_id, bytes(data), t))
    confirmed_at = []

    def hook(proc, now_ns):
        s = proc.sessions.get((0, 1))
        if s is not None and s._boot_id == 8 and not confirmed_at:
            confirmed_at.append(now_ns * 1e-9)

    proc, _ = run(merge(before, after, attack), now_hook=hook)
    sess = proc.sessions[(0, 1)]
    assert sess.tracker.counters.resets == 1 and sess.needs_info
    # the new boot's STATUS frames arrive at 1.05 s and 1.15 s (batches of 16 frames: +16 ms)
    assert confirmed_at and T0 + 1.1 < confirmed_at[0] <= T0 + 1.15 + 0.02


def rebooted_board(t_start: float, boot_id: int, n_frames: int = 1000, samples_first: bool = False) -> list:
    """The board after a reboot at ``t_start``: STATUS every 100 frames from heartbeat_seq 0 and a
    sample index from 0, and its INFO pages 150 ms in (the service asks from when it confirmed the
    reboot, and backs off). ``samples_first``: a board that streams at boot, its first STATUS 50 ms
    in."""
    col = Collector()
    b = FakeBoard(col, node=1, serial=4242, boot_id=boot_id)
    out = []
    for f in range(n_frames):
        if f % 100 == (50 if samples_first else 0):
            b.status()
        if f == 150:
            b.info()
        b.frames(1)
        out += [fd(m.arbitration_id, bytes(m.data), t_start + 0.001 * f) for m in col.sent]
        col.sent.clear()
    return out


@pytest.mark.parametrize("samples_first", [False, True])
def test_a_reboot_that_draws_the_same_boot_id_is_seen(samples_first):
    """The board ran 1 s, fell silent for 0.8 s and rebooted with the boot_id it had (1 in 256):
    its STATUS counter and its sample index start again below the old ones. Neither is a replay
    or a late frame: the reboot is confirmed (from STATUS, or from the index and then the STATUS
    that matches it), INFO is read again and the new boot's estimates come out VALID. The seen
    failure: every STATUS of the new boot refused as "going back", the board never again online."""
    before = board_stream(n_frames=1000)
    after = rebooted_board(T0 + 1.8, boot_id=7, samples_first=samples_first)
    sent = []
    proc, states = run(merge(before, after), sent=sent)
    sess = proc.sessions[(0, 1)]
    assert sess.tracker.counters.resets == 1
    assert sum(1 for _, m in sent if type(m).__name__ == "RequestInfo") >= 2  # INFO read again
    new = [s for s in states["sn4242"] if s.t_ns > (T0 + 2.2) * 1e9]
    assert len(new) > 500 and all(s.valid for s in new)
    assert sess.health()["node_conflict"]["events"] == 0
    # the board's STATUS is used again (not refused as a replay): the heartbeat is not stale
    assert sess.status is not None and sess.status_ns > (T0 + 2.5) * 1e9


def idle_board(n_status=30) -> list[can.Message]:
    """A board that does not stream: STATUS every 100 ms and INFO, nothing else."""
    col = Collector()
    b = FakeBoard(col, node=1, serial=4242, boot_id=7)
    out = []
    for k in range(n_status):
        b.status()
        if k == 0:
            b.info()
        b.k += 2000  # the sample counter runs whether it streams or not
        out += [fd(m.arbitration_id, bytes(m.data), T0 + 0.1 * k) for m in col.sent]
        col.sent.clear()
    return out


@pytest.mark.parametrize("streaming", [True, False])
def test_replayed_own_status_is_neither_a_reboot_nor_a_conflict(clean, streaming):
    """Two consecutive STATUS frames of the board's own boot, captured early and replayed in a pair
    between two heartbeats (60 ms apart, as far as their counters say), again and again: they
    progress and go back, as a same-boot_id reboot's would, but the board's own STATUS (and stream)
    go on, so nothing is confirmed or flagged. On an idle board no stream says so: the old boot's
    STATUS must have been missing 0.35 s first."""
    honest = board_stream() if streaming else idle_board()
    status = [m for m in honest if m.arbitration_id == STATUS_ID]
    pair = status[1:3]
    attack = []
    for k in range(5, 25):  # 10 ms and 70 ms after a heartbeat: both before the next one
        t = T0 + 0.1 * k + 0.01
        attack += [fd(m.arbitration_id, bytes(m.data), t + 0.06 * j) for j, m in enumerate(pair)]
    sent = []
    proc, states = run(merge(honest, attack), sent=sent)
    sess = proc.sessions[(0, 1)]
    assert sess.tracker.counters.resets == 0 and not sess.needs_info
    assert sum(1 for _, m in sent if type(m).__name__ == "RequestInfo") == 1
    assert sess.health()["node_conflict"]["events"] == 0
    assert sess.counters.implausible_status >= len(attack)
    if streaming:
        kept, wrong = score(states["sn4242"], clean)
        assert kept >= 0.99 and wrong == 0
