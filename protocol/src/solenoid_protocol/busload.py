"""Worst-case CAN (FD) frame lengths and the bus load of one streaming board.

The frame-length arithmetic follows ISO 11898-1:2015 and, term for term, the
``can_frame_bits()`` macro of the Linux kernel (``include/linux/can/length.h``,
V. Mailhol, 2023), which is the published reference the tests are checked
against (its table: classical SFF 8 bytes = 135 bits, CAN FD SFF 64 bytes =
712 bits, both with worst-case stuffing and the 3-bit intermission):

* dynamic stuffing, worst case: after the first bit, one stuff bit per four bits
  of the stuffed region, ``stuffed(n) = n + (n - 1) // 4`` (Davis et al. 2007
  write the same bound as ``floor((g + 8 s - 1) / 4)``);
* classical CAN: the stuffed region is SOF .. CRC-15 (34 + 8 n bits for an
  11-bit id), then CRC delimiter, ACK, ACK delimiter and EOF (10 bits);
* CAN FD: dynamic stuffing covers SOF .. end of the data field only; the CRC
  field (4-bit stuff count + CRC-17 for <= 16 data bytes, CRC-21 above) carries
  fixed stuff bits instead: one before the stuff count and one after every four
  bits, ``1 + (4 + crc_len) // 4`` = 6 resp. 7;
* the interframe space counted here is the 3-bit intermission (back-to-back
  frames on a busy bus, the worst case for load).

With bit-rate switching, the bit rate changes at the sample point of BRS and
back at the sample point of the CRC delimiter. Each of those two bits is
counted whole on the side holding most of it (sample points sit at 70-80 %):
BRS at the nominal rate, the CRC delimiter at the data rate -- the usual
convention (e.g. Bordoloi and Samii 2014, whose 32 nominal bits for an 11-bit
id this module reproduces). A worst-case stuff bit that follows BRS is sent
after the switch, so it is a data-phase bit; the all-worst-case bit pattern
puts 3 stuff bits before BRS for an 11-bit id, the most the 17 arbitration
bits can hold, so it maximises the nominal-rate part and the total together.

Neighbours: :mod:`.codec` owns the frames themselves; ``PROTOCOL.md`` carries
the table :func:`load_table_markdown` renders (a test keeps them equal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .codec import SAMPLES_PER_FRAME, load_dbc

__all__ = [
    "FD_PAYLOAD_LENGTHS",
    "CLASSICAL_PAIRS_PER_FRAME",
    "STATUS_RATE_HZ",
    "frame_bits",
    "frame_time_s",
    "board_load",
    "boards_per_bus",
    "BusConfig",
    "BUS_CONFIGS",
    "LoadRow",
    "load_table",
    "load_table_markdown",
]

# Data-field sizes a CAN FD DLC can express; classical CAN allows 0..8.
FD_PAYLOAD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

# An 8-byte classical frame could carry 2 pairs of 12-bit codes (6 bytes) plus a
# 2-byte counter: the hypothetical layout used to show classical CAN cannot carry the stream.
CLASSICAL_PAIRS_PER_FRAME = 2
CLASSICAL_MAX_PAYLOAD = 8
STATUS_RATE_HZ = 10.0
INTERMISSION_BITS = 3

# Bits before the data field, SOF .. DLC (RRS/RTR, IDE, FDF, res, BRS, ESI as the format has them).
_HEADER_BITS = {  # (fd, extended) -> bits
    (False, False): 19,  # SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4
    (False, True): 39,  # SOF 1, id 11, SRR 1, IDE 1, id-ext 18, RTR 1, r1 1, r0 1, DLC 4
    (True, False): 22,  # SOF 1, id 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4
    (True, True): 41,  # SOF 1, id 11, SRR 1, IDE 1, id-ext 18, RRS 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4
}
# The part of the FD header sent at the nominal rate: SOF .. BRS (the header minus ESI and DLC).
_FD_ARBITRATION_BITS = {False: 17, True: 36}
_FOOTER_BITS = 9  # ACK slot 1, ACK delimiter 1, EOF 7 (CRC delimiter is counted with the CRC)


def _stuffed(n_bits: int) -> int:
    """Worst-case length of ``n_bits`` after dynamic stuffing (5 equal, then one per 4)."""
    return n_bits + (n_bits - 1) // 4 if n_bits > 0 else 0


def _stuff_bits_before_last(n_bits: int) -> int:
    """Worst-case stuff bits inserted strictly *inside* the first ``n_bits`` (before bit n_bits)."""
    # Stuff bits follow bits 5, 9, 13, ...; one after bit k lies inside if k <= n_bits - 1.
    return max(0, (n_bits - 2) // 4)


def _fd_crc_field_bits(payload_len: int) -> int:
    crc_len = 17 if payload_len <= 16 else 21
    fixed_stuff = 1 + (4 + crc_len) // 4  # 6 for CRC-17, 7 for CRC-21
    return 4 + crc_len + fixed_stuff + 1  # stuff count, CRC, fixed stuff bits, CRC delimiter


def frame_bits(payload_len: int, fd: bool = True, brs: bool = True, extended: bool = False) -> tuple[int, int]:
    """Worst-case bits of one data frame on the wire, intermission included.

    Parameters
    ----------
    payload_len : int
        Data bytes: 0..8 for classical CAN, a value of :data:`FD_PAYLOAD_LENGTHS` for CAN FD.
    fd : bool
        CAN FD frame (``True``) or classical CAN frame.
    brs : bool
        Bit-rate switch. Ignored for classical frames, which have no BRS bit.
    extended : bool
        29-bit identifier instead of 11-bit.

    Returns
    -------
    (nominal_bits, data_bits) : tuple of int
        Bits sent at the nominal (arbitration) rate and at the data rate. Without
        BRS, and for classical frames, every bit is nominal and ``data_bits`` is 0.
    """
    n = int(payload_len)
    if n != payload_len:
        raise ValueError(f"payload_len must be an integer, got {payload_len!r}")
    if fd and n not in FD_PAYLOAD_LENGTHS:
        raise ValueError(f"a CAN FD frame carries one of {FD_PAYLOAD_LENGTHS} bytes, got {n}")
    if not fd and not 0 <= n <= CLASSICAL_MAX_PAYLOAD:
        raise ValueError(f"a classical CAN frame carries 0..8 bytes, got {n}")
    header = _HEADER_BITS[(bool(fd), bool(extended))]
    if not fd:
        # Stuffed: SOF .. CRC-15; then the CRC delimiter. (The kernel stuffs the delimiter
        # too; the count is the same, since 34 + 8 n is never 1 mod 4.)
        return _stuffed(header + 8 * n + 15) + 1 + _FOOTER_BITS + INTERMISSION_BITS, 0
    dynamic = _stuffed(header + 8 * n)
    tail = _fd_crc_field_bits(n)
    total = dynamic + tail + _FOOTER_BITS + INTERMISSION_BITS
    if not brs:
        return total, 0
    arb = _FD_ARBITRATION_BITS[bool(extended)]
    nominal = arb + _stuff_bits_before_last(arb) + _FOOTER_BITS + INTERMISSION_BITS
    return nominal, total - nominal


def frame_time_s(
    payload_len: int,
    nominal_bitrate: float,
    data_bitrate: float,
    fd: bool = True,
    brs: bool = True,
    extended: bool = False,
) -> float:
    """Worst-case bus time of one frame in seconds (intermission included).

    ``nominal_bitrate`` and ``data_bitrate`` are in bit/s; ``data_bitrate`` only
    matters for CAN FD with BRS.
    """
    _check_rates(nominal_bitrate, data_bitrate)
    nominal, data = frame_bits(payload_len, fd=fd, brs=brs, extended=extended)
    return nominal / nominal_bitrate + (data / data_bitrate if data else 0.0)


def _check_rates(nominal_bitrate: float, data_bitrate: float) -> None:
    for name, v in (("nominal_bitrate", nominal_bitrate), ("data_bitrate", data_bitrate)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive bit rate in bit/s, got {v!r}")


def _status_length() -> int:
    return load_dbc().get_message_by_name("STATUS").length


def _samples_length() -> int:
    return load_dbc().get_message_by_name("SAMPLES").length


def board_load(stream_rate_sps: float, nominal_bitrate: float, data_bitrate: float, fd: bool = True) -> float:
    """Bus load (fraction of bus time, worst-case stuffing) of one streaming board.

    The board sends SAMPLES (64 bytes, :data:`~.codec.SAMPLES_PER_FRAME` pairs) at
    ``stream_rate_sps / 20`` frames/s and STATUS (32 bytes) at 10 Hz, as CAN FD
    with BRS. For ``fd=False`` the same stream is costed as classical 8-byte
    frames: SAMPLES with 2 pairs each and STATUS split into 4 frames, at
    ``nominal_bitrate`` (``data_bitrate`` is then ignored). Commands, FAULT and
    INFO are sporadic and left to the margin below 100 %.
    """
    if not (math.isfinite(stream_rate_sps) and stream_rate_sps >= 0):
        raise ValueError(f"stream_rate_sps must be >= 0, got {stream_rate_sps!r}")
    _check_rates(nominal_bitrate, data_bitrate)
    if fd:
        samples_s = stream_rate_sps / SAMPLES_PER_FRAME * frame_time_s(_samples_length(), nominal_bitrate, data_bitrate)
        status_s = STATUS_RATE_HZ * frame_time_s(_status_length(), nominal_bitrate, data_bitrate)
    else:
        t8 = frame_time_s(CLASSICAL_MAX_PAYLOAD, nominal_bitrate, nominal_bitrate, fd=False)
        samples_s = stream_rate_sps / CLASSICAL_PAIRS_PER_FRAME * t8
        status_s = STATUS_RATE_HZ * math.ceil(_status_length() / CLASSICAL_MAX_PAYLOAD) * t8
    return samples_s + status_s


def boards_per_bus(
    stream_rate_sps: float, nominal_bitrate: float, data_bitrate: float, fd: bool = True, max_load: float = 0.70
) -> int:
    """How many boards streaming at ``stream_rate_sps`` fit on one bus at <= ``max_load``."""
    if not 0 < max_load <= 1:
        raise ValueError(f"max_load must be in (0, 1], got {max_load!r}")
    load = board_load(stream_rate_sps, nominal_bitrate, data_bitrate, fd=fd)
    if load == 0:
        raise ValueError("a board that streams nothing does not bound the number of boards")
    # The tiny relative slack keeps e.g. 0.7 / 0.35 from rounding down to 1.
    return int(math.floor(max_load / load * (1 + 1e-12)))


@dataclass(frozen=True)
class BusConfig:
    label: str
    nominal_bitrate: float
    data_bitrate: float
    fd: bool


BUS_CONFIGS = (
    BusConfig("CAN FD 1 / 2 Mbit/s", 1_000_000, 2_000_000, True),
    BusConfig("CAN FD 1 / 5 Mbit/s", 1_000_000, 5_000_000, True),
    BusConfig("classical CAN 1 Mbit/s", 1_000_000, 1_000_000, False),
)


@dataclass(frozen=True)
class LoadRow:
    config: BusConfig
    samples_frame_us: float
    frames_per_s: float
    load: float
    boards: int


def load_table(stream_rate_sps: float = 20_000, max_load: float = 0.70) -> list[LoadRow]:
    """One row per :data:`BUS_CONFIGS` entry: frame time, load per board, boards per bus."""
    rows = []
    for cfg in BUS_CONFIGS:
        if cfg.fd:
            t = frame_time_s(_samples_length(), cfg.nominal_bitrate, cfg.data_bitrate)
            fps = stream_rate_sps / SAMPLES_PER_FRAME
        else:
            t = frame_time_s(CLASSICAL_MAX_PAYLOAD, cfg.nominal_bitrate, cfg.nominal_bitrate, fd=False)
            fps = stream_rate_sps / CLASSICAL_PAIRS_PER_FRAME
        rows.append(
            LoadRow(
                cfg,
                t * 1e6,
                fps,
                board_load(stream_rate_sps, cfg.nominal_bitrate, cfg.data_bitrate, fd=cfg.fd),
                boards_per_bus(stream_rate_sps, cfg.nominal_bitrate, cfg.data_bitrate, fd=cfg.fd, max_load=max_load),
            )
        )
    return rows


def load_table_markdown(stream_rate_sps: float = 20_000, max_load: float = 0.70) -> str:
    """The bus-load table of PROTOCOL.md (Markdown), generated so the document cannot drift."""
    lines = [
        f"| bus | SAMPLES frame (worst case) | SAMPLES frames/s | load per board at {stream_rate_sps / 1000:g} kS/s "
        f"| boards per bus at <= {max_load * 100:g} % |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in load_table(stream_rate_sps, max_load):
        c = r.config
        if c.fd:
            nb, db = frame_bits(_samples_length())
            frame = f"64 B: {nb} + {db} bits = {r.samples_frame_us:.1f} us"
        else:
            (nb, _) = frame_bits(CLASSICAL_MAX_PAYLOAD, fd=False)
            frame = f"8 B ({CLASSICAL_PAIRS_PER_FRAME} pairs): {nb} bits = {r.samples_frame_us:.1f} us"
        lines.append(f"| {c.label} | {frame} | {r.frames_per_s:g} | {r.load * 100:.2f} % | {r.boards} |")
    return "\n".join(lines) + "\n"
