"""The firmware on the real plant (:class:`solenoid_sim.plant.Hardware`, DS-05A profile).

Current-loop settling, ground-truth alignment (truth sample k is the plant state at tick k*D),
and the stream's index-is-instant convention checked against the plant's own current.
"""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_protocol import codec
from solenoid_protocol.codec import BoardState, DriveMode
from solenoid_sim.board import Board
from solenoid_sim.plant import Hardware, Nonidealities
from solenoid_sim.runner import BoardConfig, build_board

NODE = 1


class Recording:
    """Keeps the raw ADC-rate truth of every hardware block (to compare with the board's picks)."""

    def __init__(self, hw: Hardware):
        self.hw = hw
        self.truth: list[dict] = []
        self.start: list[int] = []

    def __getattr__(self, name):
        return getattr(self.hw, name)

    def step(self, v, ext=None):
        self.start.append(self.hw.sample_index)
        blk = self.hw.step(v, ext)
        self.truth.append(blk.truth)
        return blk

    def field(self, name: str) -> np.ndarray:
        assert self.start[0] == 0 and all(np.diff(self.start) > 0)
        return np.concatenate([t[name] for t in self.truth])


def _cmd(board: Board, msg) -> None:
    assert board.handle_frame(*codec.encode(msg, NODE)) is None


def test_spec_from_profile():
    b = build_board(BoardConfig(node_id=2))
    s = b.spec
    assert (s.adc_rate_sps, s.dac_oversample, s.adc_bits) == (200000, 4, 12)
    assert s.voltage_scale_v_per_lsb == pytest.approx(b.hardware.scaling.voltage_scale_v_per_lsb)
    assert s.current_scale_a_per_lsb == pytest.approx(b.hardware.scaling.current_scale_a_per_lsb)
    assert s.supply_v == pytest.approx(11.7)  # +-12 V rails less 0.3 V headroom
    cal = b.info_pages()[2]
    stored = b.hardware.profile.stored_calibration
    assert (cal.cal_a_m_per_h2, cal.cal_b_m_per_h, cal.cal_c_m) == pytest.approx(
        (stored.cal_a_m_per_h2, stored.cal_b_m_per_h, stored.cal_c_m)
    )
    assert b.serial_number == 100002


def test_current_loop_settles_without_overshoot_on_the_plant():
    hw = Recording(Hardware("ds05a", Nonidealities(), seed=1))
    b = Board(NODE, hw, watchdog_timeout_ms=0)
    b.advance(12000)  # 60 ms: booted; a control-period boundary
    _cmd(b, codec.SetDrive(DriveMode.CURRENT, 0.0, 0.1))
    b.advance(12000 + 200 * 60)
    i = hw.field("current_a")[12000 : 12000 + 200 * 60]
    cycle_mean = i.reshape(-1, 200).mean(axis=1)  # the quantity the loop regulates (1 ms cycles)
    # The mover moves (the force grows with i^2 and L(x) changes): still no overshoot beyond 2 %,
    # within 2 % of the setpoint after 12 ms, within 0.5 % at the end.
    assert cycle_mean.max() < 0.1 * 1.02
    assert np.all(np.abs(cycle_mean[12:] - 0.1) < 0.1 * 0.02)
    assert abs(cycle_mean[-5:].mean() - 0.1) < 0.1 * 0.005
    assert b.state is BoardState.IDLE and b.fault_bits == 0


def test_truth_sample_k_is_the_state_at_tick_k_times_d():
    hw = Recording(Hardware("ds05a", Nonidealities(), seed=2))
    from solenoid_sim.scenarios import load_scenario

    b = Board(NODE, hw, scenario=load_scenario("modulated", frequency_hz=20.0), watchdog_timeout_ms=0)
    b.advance(12000)
    _cmd(b, codec.SetDrive(DriveMode.CURRENT, 0.0, 0.09))
    _cmd(b, codec.StreamControl(1, 10000))  # D = 20
    for step in (4, 996, 3000, 7, 20000):  # odd tick sizes on purpose
        b.advance(b.tick + step)
    chunks = b.pop_truth()
    ten = [c for c in chunks if c.decimation == 20]
    k = np.concatenate([c.k0 + np.arange(len(c)) for c in ten])
    assert np.all(np.diff(k) == 1)
    for name in ("position_m", "velocity_m_s", "current_a", "inductance_h", "force_mag_n", "force_ext_n"):
        picked = np.concatenate([c.data[name] for c in ten])
        np.testing.assert_array_equal(picked, hw.field(name)[k * 20], err_msg=name)
    assert np.ptp(np.concatenate([c.data["position_m"] for c in ten])) > 1e-5  # it moved


def test_stream_current_is_the_plant_current_at_the_sample_instant():
    """Index-is-instant on the real plant: with converters ideal, stream sample k = i(k/fs)."""
    ideal_adc = Nonidealities().replace(adc_noise=False, adc_quantisation=False)
    b = build_board(
        BoardConfig(
            node_id=NODE,
            nonideal=ideal_adc,
            seed=3,
            autostream=True,
            initial_drive=(DriveMode.CURRENT, 0.1),
            watchdog_timeout_ms=0,
        )
    )
    b.advance(200000 // 5)  # 0.2 s
    frames = [codec.decode(a, d)[1] for a, d in b.pop_tx()]
    frames = [f for f in frames if isinstance(f, codec.SamplesFrame)]
    truth = b.pop_truth()
    k_t = np.concatenate([c.k0 + np.arange(len(c)) for c in truth])
    i_t = np.concatenate([c.data["current_a"] for c in truth])
    k = np.concatenate([f.sample_index + np.arange(20) for f in frames])
    _, i = codec.codes_to_si(np.zeros(k.size), np.concatenate([f.i_codes for f in frames]), b.info_pages()[1])
    sel = k >= 2000  # after 0.1 s: settled loop, the 1 kHz ripple of ~30 mA peak remains
    ref = i_t[np.searchsorted(k_t, k[sel])]
    lsb = b.spec.current_scale_a_per_lsb
    # The ripple is inside the 5 kHz passband; what is left is re-quantisation (0.5 LSB) and the
    # ripple's few harmonics the FIR trims. A one-sample (50 µs) misalignment would be ~9 mA.
    err = i[sel] - ref
    assert np.abs(err).max() < 2.0 * lsb
    lags = range(-3, 4)
    rms = [np.sqrt(np.mean((i[sel][5:-5] - i_t[np.searchsorted(k_t, k[sel][5:-5] + lag)]) ** 2)) for lag in lags]
    assert int(np.argmin(rms)) == 3  # best alignment at lag 0
