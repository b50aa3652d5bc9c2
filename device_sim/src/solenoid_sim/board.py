"""One simulated solenoid drive board speaking protocol v1: the firmware's three parts together.

A :class:`Board` is a small composition, each part in its own module:

- :mod:`solenoid_sim.firmware` -- the state machine around one :class:`~solenoid_sim.plant.Hardware`:
  DAC waveform (DC drive + AC excitation), current loop, boot, watchdog, faults, board time;
- :mod:`solenoid_sim.commands` -- decoding, checking and executing the commands addressed to it;
- :mod:`solenoid_sim.stream` -- decimation to the stream rate and the frames it sends (SAMPLES,
  STATUS, INFO, FAULT), with the ground truth at the stream rate;
- :mod:`solenoid_sim.spec` -- the board's constants (:class:`~solenoid_sim.spec.BoardSpec`).

The board never touches a bus: :meth:`Board.handle_frame` takes received bytes, :meth:`Board.advance`
runs the hardware, and :meth:`Board.pop_tx` hands out the frames to send (``(arbitration_id, payload)``
built with :mod:`solenoid_protocol.codec`). :mod:`solenoid_sim.runner` does the I/O and pacing;
ground truth leaves through :meth:`Board.pop_truth` to :mod:`solenoid_sim.truth`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from solenoid_protocol import codec
from solenoid_protocol.codec import SAMPLES_PER_FRAME, BoardState, DriveMode, RejectCode

from .commands import CommandHandler
from .firmware import BOOT_DURATION_S, Firmware
from .nvram import Nvram
from .spec import BoardSpec
from .stream import SamplesOut, StreamEncoder, TruthChunk, info_pages

__all__ = ["Board", "BoardSnapshot"]


@dataclass(frozen=True)
class BoardSnapshot:
    """What a test may want to know about a board at one instant (board time ``tick``)."""

    node_id: int
    serial_number: int
    tick: int
    state: BoardState
    fault_bits: int
    drive_mode: DriveMode
    voltage_setpoint_v: float
    current_setpoint_a: float
    dc_output_v: float
    exc_amplitude_v: float
    exc_frequency_hz: int
    stream_rate_sps: int
    streaming: bool
    board_temperature_c: float
    cmd_accepted: int
    cmd_rejected: int
    last_reject_code: RejectCode
    tx_overruns: int
    watchdog_timeout_ms: int
    boot_id: int
    sample_counter: int
    frames_sent: int


class _Part:
    """An attribute of a :class:`Board` that lives in one of its parts (read and, if the part
    allows, written there)."""

    def __init__(self, part: str):
        self.part = part

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        if obj is None:
            return self
        return getattr(getattr(obj, self.part), self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        setattr(getattr(obj, self.part), self.name, value)


class Board:
    """One board's firmware around one ``Hardware``.

    Parameters
    ----------
    node_id : int
        CAN node id, 0..31.
    hardware : Hardware
        The plant and converters; :meth:`Hardware.step` is driven by this board.
    scenario : Scenario, optional
        External inputs and drive offsets over time (``None``: no external force).
    serial_number : int, optional
        Default ``spec.serial_base + node_id``.
    stream_rate_sps, exc_amplitude_v, exc_frequency_hz, watchdog_timeout_ms
        Power-on defaults (20 kS/s, 3 V, 1 kHz, 500 ms).
    autostream : bool
        Start streaming when boot completes (demos without a host).
    initial_drive : (DriveMode, float), optional
        Drive applied when boot completes, e.g. ``(DriveMode.CURRENT, 0.15)``.
    boot_id : int, optional
        STATUS boot id; random per boot if not given.
    nvram : Nvram, optional
        The flash holding the calibration record (:mod:`solenoid_sim.nvram`); default a fresh
        in-memory one. Boards may share one (records are kept by serial number).

    Notes
    -----
    Behaviour follows protocol/PROTOCOL.md section 4, with these choices:

    - Boot lasts 50 ms (commands rejected ``not_allowed_in_state``), then IDLE with the INFO record
      sent once; STATUS every 100 ms of board time and at once on every state change.
    - Excitation ``A sin(2 pi f n T_dac)`` from DAC update 0 = sample 0 (paper Eq. 8), so the phase
      of stream sample ``k`` is ``2 pi (k mod N) / N``, ``N = fs / f``, across rate and frequency
      changes. Voltage mode adds the scenario's offset to ``V_dc``; current mode closes an I-P loop
      on the carrier-cycle mean of the ADC current (:class:`~solenoid_sim.firmware.CurrentLoop`).
    - The watchdog (default 500 ms, 0 disables) is armed by the first well-formed command and
      restarted by every well-formed command (accepted or rejected); on expiry the DC drive ramps
      to zero over 10 ms and the state is WATCHDOG_TIMEOUT until CLEAR_FAULTS.
    - Faults latch (one FAULT frame per transition, in code order); every fault but the watchdog's
      is the FAULT state. Over-current, supply limit (amplifier clipping) and internal switch the
      output stage off at once; over-temperature and ADC saturation ramp the DC drive to zero and
      keep the excitation. CLEAR_FAULTS clears only faults whose cause is gone (last 1 ms).
    - STATUS reports what is in effect: in current mode ``voltage_setpoint_v`` is the loop's
      output, during a ramp the ramp's present value. Keep-alives are not counted.

    The parts are public: ``firmware`` (:class:`~solenoid_sim.firmware.Firmware`), ``commands``
    (:class:`~solenoid_sim.commands.CommandHandler`) and ``tx``
    (:class:`~solenoid_sim.stream.StreamEncoder`); the attributes below are theirs.
    """

    # Registers and configuration (the firmware's).
    node_id = _Part("firmware")
    hardware = _Part("firmware")
    scenario = _Part("firmware")
    spec = _Part("firmware")
    serial_number = _Part("firmware")
    boot_id = _Part("firmware")
    tick = _Part("firmware")
    state = _Part("firmware")
    fault_bits = _Part("firmware")
    drive_mode = _Part("firmware")
    voltage_setpoint_v = _Part("firmware")
    current_setpoint_a = _Part("firmware")
    exc_amplitude_v = _Part("firmware")
    exc_frequency_hz = _Part("firmware")
    stream_rate_sps = _Part("firmware")
    streaming = _Part("firmware")
    watchdog_timeout_ms = _Part("firmware")
    cmd_accepted = _Part("firmware")
    cmd_rejected = _Part("firmware")
    last_reject_code = _Part("firmware")
    coil_temperature_c = _Part("firmware")
    board_temperature_c = _Part("firmware")
    #: The runner turns this off when nobody takes the ground truth (saves the picking).
    collect_truth = _Part("firmware")
    decimation = _Part("firmware")
    t_s = _Part("firmware")
    sample_counter = _Part("firmware")
    output_enabled = _Part("firmware")
    # Transmit counters (the encoder's).
    tx_overruns = _Part("tx")
    frames_sent = _Part("tx")
    heartbeat_seq = _Part("tx")
    samples_id = _Part("tx")

    def __init__(
        self,
        node_id: int,
        hardware: Any,
        *,
        scenario: Any = None,
        spec: BoardSpec | None = None,
        serial_number: int | None = None,
        stream_rate_sps: int = 20000,
        exc_amplitude_v: float = 3.0,
        exc_frequency_hz: int = 1000,
        watchdog_timeout_ms: int = 500,
        autostream: bool = False,
        initial_drive: tuple[int, float] | None = None,
        boot_id: int | None = None,
        boot_duration_s: float = BOOT_DURATION_S,
        nvram: Nvram | None = None,
    ):
        codec.make_arbitration_id(codec.MessageType.STATUS, node_id)  # validates node_id
        #: The board's flash: the calibration record survives :meth:`power_cycle` (and, with a
        #: file, the process).
        self.nvram = nvram if nvram is not None else Nvram()
        self._power_on = dict(
            node_id=node_id,
            hardware=hardware,
            spec=spec if spec is not None else BoardSpec.from_hardware(hardware, getattr(hardware, "profile", None)),
            scenario=scenario,
            serial_number=serial_number,
            stream_rate_sps=stream_rate_sps,
            exc_amplitude_v=exc_amplitude_v,
            exc_frequency_hz=exc_frequency_hz,
            watchdog_timeout_ms=watchdog_timeout_ms,
            autostream=autostream,
            initial_drive=initial_drive,
            boot_duration_s=boot_duration_s,
        )
        self._boot(boot_id)

    def _boot(self, boot_id: int | None, start_tick: int = 0) -> None:
        a = self._power_on
        self.tx = StreamEncoder(a["node_id"])
        self.firmware = Firmware(
            a["node_id"],
            a["hardware"],
            a["spec"],
            self.tx,
            scenario=a["scenario"],
            serial_number=a["serial_number"],
            stream_rate_sps=a["stream_rate_sps"],
            exc_amplitude_v=a["exc_amplitude_v"],
            exc_frequency_hz=a["exc_frequency_hz"],
            watchdog_timeout_ms=a["watchdog_timeout_ms"],
            autostream=a["autostream"],
            initial_drive=a["initial_drive"],
            boot_id=boot_id,
            boot_duration_s=a["boot_duration_s"],
            nvram=self.nvram,
            start_tick=start_tick,
        )
        self.commands = CommandHandler(self.firmware)

    def power_cycle(self, boot_id: int | None = None) -> None:
        """Switch the board off and on again: every register back to its power-on value, a new
        boot (``boot_id`` random unless given), board time from 0; only the nvram (the stored
        calibration record) is kept. The plant is physical and carries on: the mover falls back
        to its spring's rest as the drive is gone.
        """
        self.firmware.shutdown()
        # The runner's clock does not stop: the new boot starts at the present instant (its
        # sample counter carries on; the new boot_id is what tells a host the board reset).
        self._boot(boot_id, start_tick=self.firmware.tick)

    def snapshot(self) -> BoardSnapshot:
        fw = self.firmware
        return BoardSnapshot(
            fw.node_id,
            fw.serial_number,
            fw.tick,
            fw.state,
            fw.fault_bits,
            fw.drive_mode,
            fw.voltage_setpoint_v,
            fw.current_setpoint_a,
            fw.dc_output_v,
            fw.exc_amplitude_v,
            fw.exc_frequency_hz,
            fw.stream_rate_sps,
            fw.streaming,
            fw.board_temperature_c,
            fw.cmd_accepted,
            fw.cmd_rejected,
            fw.last_reject_code,
            self.tx.tx_overruns,
            fw.watchdog_timeout_ms,
            fw.boot_id,
            fw.sample_counter,
            self.tx.frames_sent,
        )

    def info_pages(self) -> list[codec.InfoPageMsg]:
        """The INFO record as it would be sent now."""
        return info_pages(self.firmware)

    # ------------------------------------------------------------------ commands in
    def handle_frame(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RejectCode | None:
        """Execute one received frame. Returns ``None`` if accepted (or not for this board),
        else the :class:`RejectCode`. Never raises for bad input."""
        return self.commands.handle_frame(arbitration_id, data)

    # ------------------------------------------------------------------ time
    def next_frame_tick(self) -> int | None:
        """The ADC tick by which this board's next SAMPLES frame is complete (its newest sample
        final, i.e. past the decimation filter's look-ahead), or None while it is not streaming.
        A real board sends the frame then; the runner times its ticks by it."""
        fw = self.firmware
        if not fw.streaming:
            return None
        dec = fw.decimator
        last = self.tx.next_frame_start(dec.next_k) + SAMPLES_PER_FRAME - 1
        return last * dec.decimation + dec.half + 1

    def advance(self, target_tick: int) -> None:
        """Run the hardware up to ADC tick ``target_tick`` (rounded up to a DAC period)."""
        self.firmware.advance(target_tick)

    def advance_s(self, duration_s: float) -> None:
        self.firmware.advance_s(duration_s)

    def shutdown(self) -> None:
        """Power stage off (used when the simulator stops)."""
        self.firmware.shutdown()

    def raise_internal_fault(self) -> None:
        """For the runner: something went wrong in this board's tick; output off."""
        self.firmware.raise_internal_fault()

    # ------------------------------------------------------------------ frames out, for the runner
    def pop_tx(self) -> list[tuple[int, bytes]]:
        """Frames to send as ``(arbitration_id, payload)``: FAULT/INFO/STATUS, then SAMPLES."""
        return self.tx.pop_tx()

    def pop_low_rate_tx(self) -> list[tuple[int, bytes]]:
        """FAULT/INFO/STATUS frames only (the runner encodes all boards' SAMPLES in one batch)."""
        return self.tx.pop_low_rate_tx()

    def pop_samples(self) -> SamplesOut | None:
        """SAMPLES frames produced since the last call, not yet encoded (``None``: none)."""
        return self.tx.pop_samples()

    def pop_truth(self) -> list[TruthChunk]:
        return self.tx.pop_truth()

    def note_samples_sent(self, sent: int, dropped: int) -> None:
        """The runner reports a batch of this board's SAMPLES frames: sent, and dropped (overruns)."""
        self.tx.note_samples_sent(sent, dropped)

    def note_tx_result(self, arbitration_id: int, sent: bool) -> None:
        """The runner reports each frame's fate; dropped SAMPLES count as ``tx_overruns``."""
        self.tx.note_tx_result(arbitration_id, sent)
