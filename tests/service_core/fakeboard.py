"""A deterministic protocol-v1 board for service tests: an ideal R-L coil, no simulator.

It answers REQUEST_INFO, records every command it receives, sends STATUS on
demand and streams SAMPLES of the steady-state response of a series R-L circuit
to ``V_dc + A·sin(ω k/fs)`` (phase locked to the sample index, as protocol v1
requires). The inductance it reports for a position comes from the quadratic in
its own INFO record, so the plumbing tests here check the service's wiring,
not the estimator's accuracy (that is the simulator's and the bench's job).
"""

from __future__ import annotations

import contextlib
import math

import can
import numpy as np

from solenoid_protocol import (
    BoardState,
    DriveMode,
    InfoCalibration,
    InfoIdentity,
    InfoScaling,
    SetDrive,
    Status,
    decode,
    encode,
    encode_samples_batch,
)

V_LSB = 24.0 / 4096
I_LSB = 1.0 / 4096
A_CAL, B_CAL, C_CAL = 33.5, -1.56, 0.0178  # paper Table 1 in SI (m/H^2, m/H, m)


def l_of_x(x_m: float) -> float:
    """Lower branch of x = aL^2 + bL + c."""
    return (-B_CAL - math.sqrt(B_CAL**2 - 4 * A_CAL * (C_CAL - x_m))) / (2 * A_CAL)


class FakeBoard:
    def __init__(
        self,
        bus: can.BusABC,
        node: int = 1,
        serial: int = 4242,
        fs: int = 20000,
        f_exc: int = 1000,
        r_ohm: float = 20.0,
        x_m: float = 0.003,
        v_dc: float = 2.0,
        amp_v: float = 3.0,
        boot_id: int = 7,
    ):
        self.bus, self.node, self.serial = bus, node, serial
        self.fs, self.f_exc, self.r, self.x, self.v_dc, self.amp = fs, f_exc, r_ohm, x_m, v_dc, amp_v
        self.boot_id = boot_id
        self.k = 0  # next sample index
        self.seq = 0
        self.heartbeat_seq = 0  # +1 per STATUS, as a board's (a new boot is confirmed by its progress)
        self.commands: list = []
        self.drive = SetDrive(int(DriveMode.VOLTAGE), v_dc, 0.0)

    # ---------------------------------------------------------------- out
    def _send(self, msg) -> None:
        arb, data = encode(msg, self.node)
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False))

    def status(self) -> None:
        self._send(
            Status(
                1,
                int(BoardState.STREAMING),
                int(self.drive.drive_mode),
                0,
                self.v_dc,
                0.0,
                self.amp,
                self.f_exc,
                self.fs,
                25.0,
                0,
                len(self.commands),
                0,
                0,
                self.boot_id,
                self.k & 0xFFFFFFFF,
                500,
                self.heartbeat_seq,
            )
        )
        self.heartbeat_seq = (self.heartbeat_seq + 1) & 0xFF

    def info(self) -> None:
        self._send(InfoIdentity(3, 1, 1, 0, 0, 12, 20, self.serial, 200000, self.fs, self.amp, float(self.f_exc)))
        self._send(InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6))
        self._send(self.info_calibration())

    def info_calibration(self) -> InfoCalibration:
        """INFO page 2 (a subclass states another calibration by overriding this)."""
        return InfoCalibration(
            1,
            A_CAL,
            B_CAL,
            C_CAL,
            4.55,
            50.0,
            0.0048,
            0.003,
            20.0,
            20.0,
            0.0,
            0.005,
            l_of_x(0.005),
            l_of_x(0.0),
            1000.0,
        )

    def waveform(self, k0: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        k = np.arange(k0, k0 + n)
        w = 2 * math.pi * self.f_exc
        L = l_of_x(self.x)
        z = complex(self.r, w * L)
        ph = w * k / self.fs
        v = self.v_dc + self.amp * np.sin(ph)
        i = self.v_dc / self.r + (self.amp / abs(z)) * np.sin(ph - math.atan2(w * L, self.r))
        return v, i

    def frames(self, n_frames: int, skip: int = 0) -> None:
        """Send ``n_frames`` SAMPLES frames (after silently dropping ``skip`` frames)."""
        self.k += 20 * skip
        self.seq = (self.seq + skip) & 0xFF
        v, i = self.waveform(self.k, 20 * n_frames)
        vc = np.clip(np.round(v / V_LSB + 2048), 0, 4095).astype(np.uint16).reshape(n_frames, 20)
        ic = np.clip(np.round(i / I_LSB + 2048), 0, 4095).astype(np.uint16).reshape(n_frames, 20)
        seqs = (self.seq + np.arange(n_frames)) & 0xFF
        idx = (self.k + 20 * np.arange(n_frames)) % (1 << 24)
        for row in encode_samples_batch(seqs, idx, vc, ic):
            self.bus.send(
                can.Message(
                    arbitration_id=0x200 | self.node,
                    data=row.tobytes(),
                    is_fd=True,
                    bitrate_switch=True,
                    is_extended_id=False,
                )
            )
        self.k += 20 * n_frames
        self.seq = (self.seq + n_frames) & 0xFF

    # ---------------------------------------------------------------- in
    def poll(self) -> list:
        """Handle every frame waiting on the bus; returns the commands received."""
        got = []
        while (m := self.bus.recv(0.0)) is not None:
            if (m.arbitration_id & 0x1F) != self.node:
                continue
            try:
                _, msg = decode(m.arbitration_id, m.data)
            except Exception:
                continue
            got.append(msg)
            self.commands.append(msg)
            name = type(msg).__name__
            if name == "RequestInfo":
                self.info()
            elif name == "SetDrive":
                self.drive = msg
        return got


@contextlib.contextmanager
def service_on_virtual_bus(chan: str, port: int | None = None, board_cls=None, **service_kw):
    """A started Service and a fake board (``board_cls``, default :class:`FakeBoard`) on python-can
    virtual channel ``chan``; Zenoh listening on ``127.0.0.1:port`` (none without a port), the
    keep-alive always on. Yields ``(service, board)``; stops the service and both buses after."""
    from solenoid_service.config import parse_config
    from solenoid_service.runtime.service import Service

    board_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    svc_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": chan}],
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"] if port else []},
            "keepalive": {"mode": "always"},
        }
    )
    svc = Service(cfg, buses=[svc_bus], **service_kw)
    svc.start()
    try:
        yield svc, (board_cls or FakeBoard)(board_bus)
    finally:
        svc.stop()
        board_bus.shutdown()
        svc_bus.shutdown()
