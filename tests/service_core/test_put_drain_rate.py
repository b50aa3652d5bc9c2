"""The service's command-put drain follows the forwarding rate (issue 13).

A controller streams a drive setpoint per estimate (1 kHz) and the service forwards up to
``[limits] max_command_rate_hz`` of them; the drain that takes puts off Zenoh's ring used to
wait a fixed 5 ms between passes, so of a 1 kHz stream it handed on one put in five (the rest
"coalesced") and the board's DC drive moved in steps five times as large, which the
LOW_CARRIER gate then refused (tests/service_core/test_setpoint_steps_carrier.py). With the
drain at one send period, a stream slower than that rate reaches the command handler whole.
"""

import threading
import time

import zenoh

from solenoid_protocol.zenoh_config import loopback_config
from solenoid_service.runtime.zenoh_io import ZenohIO

N_PUTS = 150
SPACING_S = 0.002  # 500 Hz: slower than a 1 kHz drain, faster than the old 5 ms one


def handled_fraction(put_poll_s: float) -> float:
    session = zenoh.open(loopback_config())
    handled, lock = [], threading.Lock()

    def on_command(board, verb, payload):
        with lock:
            handled.append((board, verb))
        return True, {}

    zio = ZenohIO(session, "solenoid", "svc", on_command, lambda board: None, owns_session=True, put_poll_s=put_poll_s)
    try:
        pub = session.declare_publisher("solenoid/sn1/cmd/current")
        time.sleep(0.2)  # the command subscriber is declared
        t_next = time.monotonic()
        for k in range(N_PUTS):
            pub.put(f'{{"current_a": {k * 1e-4:.4f}}}')
            t_next += SPACING_S
            time.sleep(max(0.0, t_next - time.monotonic()))
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # the last put is never coalesced: wait for it
            with lock:
                if handled and time.monotonic() > t_next + 0.1:
                    break
            time.sleep(0.02)
        with lock:
            return len(handled) / N_PUTS
    finally:
        zio.close()


def test_a_stream_slower_than_the_drain_is_handled_whole_and_the_old_drain_coalesced_it():
    fast = handled_fraction(1e-3)
    slow = handled_fraction(5e-3)
    # at 500 Hz a 1 ms drain takes each put on its own pass (a loaded box may merge a few);
    # a 5 ms one takes about one in 2.5
    assert fast > 0.8, f"1 ms drain handled only {fast:.0%} of the puts"
    assert slow < 0.6, f"5 ms drain handled {slow:.0%}"
