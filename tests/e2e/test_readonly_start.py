"""Start-up on a read-only file system: the numba cache decision, the seed cache, the Python paths.

The shipped unit (DynamicUser, ProtectSystem=strict, no home) and the image (uid 10001, read-only
root, HOME=/nonexistent) give the service no place numba would cache in by itself; it used to
exit at import ("cannot cache function '_horner2': no locator available"). Here the real
``solenoid-service`` runs the way they run it: from a read-only copy of the package, HOME
unwritable, on a read-only bind mount (root ignores permission bits, not EROFS), in a scratch
root laid out like tests/deploy/test_deploy_systemd.py lays out the units. It must publish its first estimate
within 10 s of process start (of its own CPU time: the wall time on a loaded box measures the
other processes too), cache or no cache, and say in one line when it cannot cache.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import psutil
import pytest
import zenoh

from solenoid_protocol.zenoh_config import loopback_config
from solenoid_service.estimate import _jit
from solenoid_service.estimate.fit import fit_surface
from solenoid_service.estimate.models import Calibration, SurfaceCalibration
from solenoid_service.estimate.observer import KalmanEstimator, update_batch

from .conftest import BIN, Collector, Proc, free_port, new_group

REPO = Path(__file__).resolve().parents[2]
SERVICE_SRC = REPO / "service" / "src"
FIRST_ESTIMATE_S = 10.0  # the goal: wall time from process start, on an idle box
# On a loaded 2-core box the wall time measures the other processes as much as the service (the
# bound failed under `make test` with two busy loops beside it), so the test holds the service's own
# CPU time to the goal instead, and its wall time only to a sanity bound. What this guards against,
# a numba compile in the service process, costs about 12 s of CPU on an idle box (56 s wall in
# issue 12); bench/bench_startup.py measured 0.6-0.7 s of CPU to the first estimate without one.
FIRST_ESTIMATE_WALL_BOUND_S = 60.0
BOARD = "sn100001"


# ------------------------------------------------------------------ the cache decision (no compile)
def _blocked(tmp_path: Path) -> Path:
    """A path no user can create a directory under (its parent is a regular file; root too)."""
    f = tmp_path / "a-file"
    f.write_text("")
    return f / "sub"


@pytest.fixture(autouse=True)
def _no_shm(tmp_path, monkeypatch):
    """This host's /dev/shm is writable: the decision tests do without it (a missing dir is skipped)."""
    monkeypatch.setattr(_jit, "SHM_DIR", str(tmp_path / "no-shm"))


def test_no_writable_place_turns_caching_off_and_says_why(tmp_path, monkeypatch):
    b = _blocked(tmp_path)
    shm = tmp_path / "shm"
    shm.mkdir()
    (shm / f"solenoid-service-numba-{os.geteuid()}").write_text("")  # the name taken by a file
    monkeypatch.setattr(_jit, "SHM_DIR", str(shm))
    env = {
        "NUMBA_CACHE_DIR": str(b / "n"),
        "CACHE_DIRECTORY": str(b / "c"),
        "XDG_CACHE_HOME": str(b / "x"),
        "HOME": str(b / "h"),
        "TMPDIR": str(b / "t"),
    }
    st = _jit.decide(env)
    assert not st.enabled and st.cache_dir is None
    assert [r.split("=")[0] for r in st.rejected] == [
        "NUMBA_CACHE_DIR",
        "CACHE_DIRECTORY",
        "XDG_CACHE_HOME",
        "HOME",
        "temp dir",
        "/dev/shm",
    ]
    assert all("Not a directory" in r for r in st.rejected[:-1]) and "File exists" in st.rejected[-1], st.rejected


def test_candidates_in_order(tmp_path):
    b = _blocked(tmp_path)
    env = {"NUMBA_CACHE_DIR": str(b), "CACHE_DIRECTORY": str(tmp_path / "sd"), "HOME": str(tmp_path / "home")}
    st = _jit.decide(env)
    # an unwritable NUMBA_CACHE_DIR is passed over for systemd's CacheDirectory=
    assert (st.source, st.cache_dir) == ("CACHE_DIRECTORY", str(tmp_path / "sd" / "numba"))
    st = _jit.decide({"HOME": str(tmp_path / "home"), "TMPDIR": str(b)})
    assert st.cache_dir == str(tmp_path / "home" / ".cache" / "solenoid-service" / "numba")
    st = _jit.decide({"NUMBA_CACHE_DIR": str(tmp_path / "n"), "HOME": str(tmp_path / "home")})
    assert st.source == "NUMBA_CACHE_DIR"


def test_shared_temp_dir_is_refused_unless_private(tmp_path):
    tmp = tmp_path / "tmp"
    planted = tmp / f"solenoid-service-numba-{os.geteuid()}"
    planted.mkdir(parents=True)
    planted.chmod(0o777)  # someone could put compiled code there that we would run
    st = _jit.decide({"TMPDIR": str(tmp), "HOME": str(_blocked(tmp_path))})
    assert not st.enabled and "writable by others" in st.rejected[-1]
    planted.chmod(0o700)
    assert _jit.decide({"TMPDIR": str(tmp), "HOME": str(_blocked(tmp_path))}).cache_dir == str(planted)


def test_seed_is_copied_only_into_an_empty_cache(tmp_path):
    seed = tmp_path / "seed" / "pkg_0123"
    seed.mkdir(parents=True)
    (seed / "k.nbi").write_bytes(b"seed index")
    (seed / "k.nbc").write_bytes(b"seed code")
    st = _jit.decide({"NUMBA_CACHE_DIR": str(tmp_path / "c"), _jit.SEED_ENV: str(tmp_path / "seed")})
    assert st.seeded_from == str(tmp_path / "seed")
    assert (tmp_path / "c" / "pkg_0123" / "k.nbc").read_bytes() == b"seed code"
    (tmp_path / "c" / "pkg_0123" / "k.nbi").write_bytes(b"newer index")
    st = _jit.decide({"NUMBA_CACHE_DIR": str(tmp_path / "c"), _jit.SEED_ENV: str(tmp_path / "seed")})
    assert st.seeded_from is None and (tmp_path / "c" / "pkg_0123" / "k.nbi").read_bytes() == b"newer index"


# ------------------------------------------------------------------ the Python paths equal the kernels
def _surface() -> SurfaceCalibration:
    xg, ig = np.meshgrid(np.linspace(0.0002, 0.0048, 40), np.linspace(0.0, 0.2, 6))
    lh = (0.0178 - 1.9 * xg) * (1.0 - 0.05 * (ig / 0.2) ** 2)
    return fit_surface(lh.ravel(), ig.ravel(), xg.ravel()).model


@pytest.fixture
def deferred(monkeypatch):
    """The state the daemon is in while its kernels compile: call sites take the Python paths."""

    def set_ready(ready: bool) -> None:
        monkeypatch.setattr(_jit, "_deferred", True)
        monkeypatch.setattr(_jit, "_state", _jit.COMPILED if ready else _jit.COMPILING)

    return set_ready


def test_surface_numpy_path_equals_kernel(deferred):
    m = _surface()
    rng = np.random.default_rng(5)
    lh = rng.uniform(0.0178 - 1.9 * 0.0052, 0.0178, 400)  # some beyond the box: NaN and False both ways
    cur = rng.uniform(-0.25, 0.25, 400)
    deferred(True)
    want = m.evaluate(lh, cur)
    want_x = m.position_m(lh, cur)
    deferred(False)
    got = m.evaluate(lh, cur)
    assert 0 < want.in_range.sum() < lh.size
    np.testing.assert_array_equal(got.in_range, want.in_range)
    np.testing.assert_allclose(got.position_m, want.position_m, rtol=1e-12, atol=0, equal_nan=True)
    np.testing.assert_allclose(got.dl_dx_h_per_m, want.dl_dx_h_per_m, rtol=1e-12, atol=0, equal_nan=True)
    np.testing.assert_allclose(m.position_m(lh, cur), want_x, rtol=1e-12, atol=0, equal_nan=True)


def test_switch_to_the_kernel_mid_stream_keeps_the_results(deferred):
    """A board that starts on the Python path and switches between two batches (as at start-up)."""
    cal = Calibration(
        _surface(),
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.003,
        r_nominal_ohm=20.0,
        r_reference_c=20.0,
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        cal_frequency_hz=1000.0,
    )
    rng = np.random.default_rng(3)
    n = 400
    t = 0.001 * np.arange(1, n + 1)
    x = 0.0025 + 0.0004 * np.sin(2 * np.pi * 5 * t) + rng.normal(0, 10e-6, n)
    i = 0.08 + 0.02 * np.sin(2 * np.pi * 3 * t)
    valid = np.ones(n, bool)
    deferred(True)
    ref = update_batch(KalmanEstimator(cal), t, x, i, valid, t + 0.0005)
    kf = KalmanEstimator(cal)
    deferred(False)
    a = update_batch(kf, t[:150], x[:150], i[:150], valid[:150], t[:150] + 0.0005)
    deferred(True)
    b = update_batch(kf, t[150:], x[150:], i[150:], valid[150:], t[150:] + 0.0005)
    for f in ("position_m", "velocity_m_s", "force_ext_n", "force_mag_n"):
        got = np.concatenate([getattr(a, f), getattr(b, f)])
        assert np.all(np.isfinite(got)), f
        np.testing.assert_allclose(got, getattr(ref, f), rtol=1e-9, atol=1e-15, err_msg=f)


# ------------------------------------------------------------------ a seed made at build time
_STATS = """
import json, sys
from solenoid_service.estimate import _jit, _kf_kernel as K, _surface_kernel as c
from solenoid_service.runtime import kernels
kernels.warm_up_all()
st = _jit.cache_status()
out = {"cache_dir": st.cache_dir, "seeded_from": st.seeded_from}
for name, f in (("kf_batch", K.kf_batch), ("poly2_flat", c.poly2_flat), ("surface_evaluate", c.surface_evaluate)):
    out[name] = {"hits": sum(f.stats.cache_hits.values()), "misses": sum(f.stats.cache_misses.values())}
print(json.dumps(out))
"""


def _stats(env: dict) -> dict:
    p = subprocess.run(
        [sys.executable, "-c", _STATS], env={**os.environ, **env}, capture_output=True, text=True, timeout=280
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_seed_made_from_the_same_files_loads_without_compiling(tmp_path):
    """numba keys a cache entry on the source's directory and content (0.68: a hash, not mtime), so a
    seed warmed from the installed files, copied into an empty cache elsewhere, is a hit."""
    seed, fresh = tmp_path / "seed", tmp_path / "runtime-cache"
    made = _stats({"NUMBA_CACHE_DIR": str(seed)})  # a cold compile, as an image build would do
    assert all(made[k]["misses"] > 0 for k in ("kf_batch", "poly2_flat", "surface_evaluate")), made
    for p in seed.rglob("*"):  # the image's seed is read-only
        p.chmod(p.stat().st_mode & ~0o222)
    got = _stats({"NUMBA_CACHE_DIR": str(fresh), _jit.SEED_ENV: str(seed)})
    assert got["seeded_from"] == str(seed) and got["cache_dir"] == str(fresh)
    for k in ("kf_batch", "poly2_flat", "surface_evaluate"):
        assert got[k] == {"hits": 1, "misses": 0}, got


# ------------------------------------------------------------------ the real service, read-only
def _read_only_mounts(root: Path, writable: Path | None) -> list[str]:
    """A command prefix: a private mount namespace where ``root`` is a read-only bind of itself
    (EROFS for root too, which writes through any permission bit), /dev/shm a fresh tmpfs, and
    ``writable``, if given, is
    bound onto ``<root>/var/cache/solenoid-service`` the way systemd provides ``CacheDirectory=``.
    The mounts vanish with the process; nothing is mounted outside it. Needs CAP_SYS_ADMIN in the
    test's namespace, which tools/in-netns gives (root, or a user namespace mapped to root)."""
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("unshare (util-linux) not found")
    # A private /dev/shm (Zenoh needs it writable) where the cache's last fallback name is taken.
    script = (
        'set -e; mount --bind "$R" "$R"; mount -o remount,bind,ro "$R" "$R"; '
        'mount -t tmpfs -o size=64m,mode=1777 tmpfs /dev/shm; : > "/dev/shm/solenoid-service-numba-$(id -u)"; '
    )
    if writable is not None:
        script += 'mount --bind "$W" "$R/var/cache/solenoid-service"; '
    script += 'exec "$@"'
    return [
        unshare,
        "--mount",
        "--propagation",
        "private",
        "--",
        "env",
        f"R={root}",
        f"W={writable or ''}",
        "sh",
        "-c",
        script,
        "sh",
    ]


@pytest.fixture
def scratch_root(tmp_path):
    """<root>/opt/solenoid/src (a copy of the package), /etc/solenoid, /var/cache; no home. The
    service sees all of it read-only (see _read_only_mounts)."""
    root = tmp_path / "root"
    shutil.copytree(
        SERVICE_SRC, root / "opt" / "solenoid" / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
    )
    (root / "etc" / "solenoid").mkdir(parents=True)
    (root / "var" / "cache" / "solenoid-service").mkdir(parents=True)
    (root / "tmp").mkdir()
    return root


def _wait_for_board(group: str, sim: Proc, timeout_s: float = 90.0) -> None:
    """Until the simulated board's 10 Hz STATUS heartbeat is on the bus."""
    bus = can.Bus(interface="udp_multicast", channel=group, hop_limit=0, fd=True)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if bus.recv(0.5) is not None:
                return
            assert sim.p.poll() is None, sim.output()
        pytest.fail(f"no frame from the simulator within {timeout_s} s\n{sim.output()}")
    finally:
        bus.shutdown()


def _start(root: Path, *, cache_directory: Path | None, log: Path, chain: str = "auto"):
    """The sim, a collector listening for the service, then the service in its read-only view."""
    sim_port, col_port, group = free_port(), free_port(), new_group()
    sim = Proc(
        [
            str(BIN / "solenoid-sim"),
            "-i",
            "udp_multicast",
            "-c",
            group,
            "--bus-option",
            "hop_limit=0",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{sim_port}",
            "--log-level",
            "WARNING",
            "--nodes",
            "1",
            "--scenario",
            "free",
        ],
        log.with_name("sim.log"),
    )
    _wait_for_board(group, sim)  # the clock below is the service's start-up, not the simulator's
    zc = loopback_config(listen=[f"tcp/127.0.0.1:{col_port}"], connect=[f"tcp/127.0.0.1:{sim_port}"])
    col = Collector(zenoh.open(zc)).start()
    health: list[dict] = []
    hsub = col.session.declare_subscriber(
        "solenoid/service/ro/health", lambda s: health.append(json.loads(s.payload.to_bytes()))
    )
    cfg = root / "etc" / "solenoid" / "service.toml"
    cfg.write_text(
        "\n".join(
            [
                "[service]",
                'name = "ro"',
                "[keepalive]",
                'mode = "always"',
                "[[can]]",
                'interface = "udp_multicast"',
                f'channel = "{group}"',
                "[can.options]",
                "hop_limit = 0",
                "[zenoh]",
                "listen = []",
                f'connect = ["tcp/127.0.0.1:{col_port}"]',
                "[estimation]",
                f'chain = "{chain}"',  # the numba cache is only used by the Python chain
            ]
        )
        + "\n"
    )
    blocked = root / "nonexistent"  # the image's HOME; it cannot be created on a read-only root
    env = {
        "HOME": str(blocked),
        "XDG_CACHE_HOME": str(blocked / ".cache"),
        "NUMBA_CACHE_DIR": str(blocked / "numba"),
        "TMPDIR": str(root / "tmp"),  # read-only too: the harshest case (the unit's PrivateTmp is writable)
        "PYTHONPATH": str(root / "opt" / "solenoid" / "src"),
        "PYTHONDONTWRITEBYTECODE": "1",
        "MPLCONFIGDIR": str(blocked / "mpl"),
        "PYTHONUNBUFFERED": "1",
        _jit.SEED_ENV: "",
    }
    if cache_directory is not None:  # systemd's CacheDirectory=solenoid-service
        env["CACHE_DIRECTORY"] = str(root / "var" / "cache" / "solenoid-service")
    wrap = _read_only_mounts(root, cache_directory)
    where = subprocess.run(
        [*wrap, sys.executable, "-c", "import solenoid_service; print(solenoid_service.__file__)"],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert where.stdout.strip().startswith(str(root)), (where.stdout, where.stderr)  # the read-only copy runs

    def launch(log_path: Path):
        """Start (another) service process in the same view; returns (start time ns, process)."""
        t = time.time_ns()
        return t, Proc([*wrap, str(BIN / "solenoid-service"), "--config", str(cfg)], log_path, env=env)

    t0, svc = launch(log)
    sim.launch = launch  # for a restart (the warm-cache case)
    return sim, svc, col, hsub, health, t0


def _first_state(col: Collector, t0_ns: int, svc: Proc) -> tuple[float | None, float]:
    """(wall s from process start, the service process's own CPU s by then) at its first estimate;
    wall None: none within the bound. The process is the service itself: unshare, env and sh exec
    into it. Its compile subprocess is a child and not counted."""
    ok = col.wait(lambda c: any(k.endswith(f"{BOARD}/state") for _, k, _ in c.states), FIRST_ESTIMATE_WALL_BOUND_S)
    try:
        t = psutil.Process(svc.pid).cpu_times()
        cpu_s = t.user + t.system
    except psutil.NoSuchProcess:
        cpu_s = float("nan")  # exited: the caller's assertions say so with the log
    return ((col.states[0][0] - t0_ns) / 1e9 if ok else None), cpu_s


@pytest.mark.slow
def test_read_only_without_any_cache_estimates_within_10_s(scratch_root, tmp_path):
    sim, svc, col, hsub, health, t0 = _start(scratch_root, cache_directory=None, log=tmp_path / "service.log")
    try:
        first, cpu_s = _first_state(col, t0, svc)
        out = svc.output()
        assert first is not None, out + sim.output()
        assert cpu_s < FIRST_ESTIMATE_S, f"first estimate after {cpu_s:.1f} s of CPU ({first:.1f} s wall)\n{out}"
        assert col.wait(lambda c: sum(1 for _, _, s in c.states if s.valid) > 100, 30), out
        assert col.wait(lambda c: bool(health), 10), out
        k = health[-1]["kernels"]
        # nothing to cache in: no compile at all (one in process would stall the service)
        assert k["cache_dir"] is None and k["state"] == "python", k
        assert svc.p.poll() is None, out
        out = svc.output()
        lines = [ln for ln in out.splitlines() if "numba cache disabled" in ln]
        assert len(lines) == 1 and "NUMBA_CACHE_DIR" in lines[0], out
        assert "Traceback" not in out and "no locator" not in out, out
    finally:
        hsub.undeclare()
        col.close()
        col.session.close()
        svc.stop()
        sim.stop()
    print(f"read-only, no cache: first estimate {first:.2f} s after process start ({cpu_s:.2f} s CPU)")


@pytest.mark.slow
@pytest.mark.timeout(900)  # a cold compile: ~12 s idle, 150 s seen at load 20 on the 2-core box
def test_unit_layout_caches_in_cache_directory_and_switches_to_the_kernels(scratch_root, tmp_path):
    cdir = tmp_path / "var-cache-solenoid-service"  # outside the read-only root, bound into it
    cdir.mkdir()
    sim, svc, col, hsub, health, t0 = _start(
        scratch_root, cache_directory=cdir, log=tmp_path / "service.log", chain="python"
    )
    try:
        first, cpu_s = _first_state(col, t0, svc)
        out = svc.output()
        assert first is not None and cpu_s < FIRST_ESTIMATE_S, (
            f"first estimate {first} s after start, {cpu_s} s CPU\n{out}"
        )
        # the cold compile runs in a subprocess meanwhile; a minute or more on a loaded 2-core box
        assert col.wait(lambda c: health and health[-1]["kernels"]["state"] == "compiled", 240), (
            health[-1:],
            svc.output(),
        )
        k = health[-1]["kernels"]
        assert k["cache_dir"] == str(scratch_root / "var/cache/solenoid-service/numba"), k
        assert k["compiled_in"] == "subprocess", k
        assert any(cdir.rglob("*.nbi")), "nothing cached in CacheDirectory="
        # Estimates go on through the switch. Counted whatever their flags: on a loaded box a late
        # keep-alive trips the board's drive watchdog, a fault that (for now) invalidates them.
        n = len(col.states)
        assert col.wait(lambda c: sum(1 for _, _, s in c.states[n:] if np.isfinite(s.inductance_h)) > 200, 60), (
            svc.output()
        )
        assert svc.p.poll() is None
        out = svc.output()
        assert "Traceback" not in out and "numba cache disabled" not in out, out
        assert svc.stop() == 0, out
        # A restart (systemd's Restart=, a reboot): the kernels come from the cache, no compiler runs.
        health.clear()
        t1, svc = sim.launch(tmp_path / "service-restart.log")
        assert col.wait(lambda c: health and health[-1]["kernels"]["state"] == "compiled", 120), (
            health[-1:],
            svc.output(),
        )
        k2 = health[-1]["kernels"]
        assert k2["compiled_in"] == "cache", k2
        assert "compiled in a subprocess" not in svc.output(), svc.output()
    finally:
        hsub.undeclare()
        col.close()
        col.session.close()
        svc.stop()
        sim.stop()
    print(
        f"unit layout, cold cache: first estimate {first:.2f} s ({cpu_s:.2f} s CPU), "
        f"kernels after {k['ready_after_s']} s; "
        f"restart: kernels after {k2['ready_after_s']} s"
    )
