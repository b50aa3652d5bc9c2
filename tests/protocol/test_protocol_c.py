"""The C code cantools generates from the DBC packs and unpacks the golden vectors bit for bit.

Generated at test time (nothing generated is committed), compiled with warnings
as errors together with protocol/c/golden_check.c, and run on golden_vectors.txt.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from proto_strategies import PROTOCOL_DIR

from solenoid_protocol import codec

GCC = shutil.which("gcc")
CFLAGS = ["-std=c11", "-O0", "-Wall", "-Wextra", "-Werror"]
VECTORS = Path(codec.dbc_path()).with_name("golden_vectors.txt")

pytestmark = [pytest.mark.slow, pytest.mark.skipif(GCC is None, reason="gcc is not installed")]


def _build(out: Path, *cantools_options: str) -> Path:
    gen = out / "gen"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cantools",
            "generate_c_source",
            "--database-name",
            "solenoid_v1",
            *cantools_options,
            "-o",
            str(gen),
            codec.dbc_path(),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    subprocess.run(
        [sys.executable, str(PROTOCOL_DIR / "tools" / "make_golden.py"), "--c-fields", str(gen)],
        check=True,
        capture_output=True,
        text=True,
    )
    exe = out / "golden_check"
    build = subprocess.run(
        [
            GCC,
            *CFLAGS,
            f"-I{gen}",
            str(PROTOCOL_DIR / "c" / "golden_check.c"),
            str(gen / "solenoid_v1.c"),
            "-o",
            str(exe),
        ],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
    return exe


@pytest.fixture(scope="module", params=[(), ("--use-float",)], ids=["double", "use-float"])
def golden_check(request, tmp_path_factory):
    return _build(tmp_path_factory.mktemp("c"), *request.param)


def test_generated_c_matches_golden_vectors(golden_check):
    run = subprocess.run([str(golden_check), str(VECTORS)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.startswith("golden_check: ") and run.stdout.rstrip().endswith("OK")


def test_golden_check_detects_a_wrong_vector(golden_check, tmp_path):
    # The checker must fail on a corrupted vector, or a passing run would prove nothing.
    text = VECTORS.read_text(encoding="utf-8")
    assert "S sample_counter 123456\n" in text
    bad = tmp_path / "bad.txt"
    bad.write_text(text.replace("S sample_counter 123456\n", "S sample_counter 123457\n", 1), encoding="utf-8")
    run = subprocess.run([str(golden_check), str(bad)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 1 and "sample_counter" in run.stderr


# --------------------------------------------------------------------- STATE v1 / TRUTH v1 in C
STATE_HEADER_DIR = PROTOCOL_DIR / "c"
GXX = shutil.which("g++")


@pytest.fixture(scope="module")
def state_check(tmp_path_factory):
    # -pedantic: the header is plain C11 (its _Static_asserts are part of the check).
    exe = tmp_path_factory.mktemp("state") / "state_check"
    build = subprocess.run(
        [GCC, *CFLAGS, "-pedantic", f"-I{STATE_HEADER_DIR}", str(STATE_HEADER_DIR / "state_check.c"), "-o", str(exe)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
    return exe


def test_c_header_decodes_golden_state_and_truth_payloads(state_check):
    run = subprocess.run([str(state_check), str(VECTORS)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stdout + run.stderr
    # 3 STATE vectors x 16 fields + 2 TRUTH headers x 7 fields + 7 arrays x 3 samples (make_golden.py)
    assert run.stdout.strip() == "state_check: 3 STATE and 2 TRUTH payloads, 83 values OK"


@pytest.mark.parametrize(
    "old, new, what",
    [
        ("F position_m 0x3AFDF3B6\n", "F position_m 0x3AFDF3B7\n", "position_m"),  # one f32 bit
        ("S seq 42\n", "S seq 43\n", "seq"),
        ("A current_a 3 0x3DCCCCCD", "A current_a 3 0x3DCCCCCE", "current_a[0]"),
    ],
)
def test_state_check_detects_a_wrong_value(state_check, tmp_path, old, new, what):
    # The checker must fail on a corrupted vector, or a passing run would prove nothing.
    text = VECTORS.read_text(encoding="utf-8")
    assert old in text, old
    bad = tmp_path / "bad.txt"
    bad.write_text(text.replace(old, new, 1), encoding="utf-8")
    run = subprocess.run([str(state_check), str(bad)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 1 and what in run.stderr, run.stderr


def test_state_header_rejects_a_wrong_layout(tmp_path):
    # The _Static_asserts are what keep the struct on the wire layout: moving a field breaks the build.
    text = (STATE_HEADER_DIR / "solenoid_state.h").read_text(encoding="utf-8")
    swapped = text.replace("    uint16_t flags;", "    uint32_t flags;", 1)
    assert swapped != text
    (tmp_path / "solenoid_state.h").write_text(swapped, encoding="utf-8")
    (tmp_path / "t.c").write_text('#include "solenoid_state.h"\nint main(void) { return 0; }\n', encoding="utf-8")
    build = subprocess.run(
        [GCC, *CFLAGS, f"-I{tmp_path}", str(tmp_path / "t.c"), "-o", str(tmp_path / "t")],
        capture_output=True,
        text=True,
    )
    assert build.returncode != 0 and "STATE v1 seq offset" in build.stderr


@pytest.mark.skipif(GXX is None, reason="g++ is not installed")
def test_state_header_compiles_as_cxx(tmp_path):
    src = tmp_path / "t.cpp"
    src.write_text(
        '#include "solenoid_state.h"\nint main() { struct solenoid_state_v1 s = {};\n'
        "  return solenoid_state_v1_is_valid(&s); }\n",
        encoding="utf-8",
    )
    build = subprocess.run(
        [
            GXX,
            "-std=c++11",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            f"-I{STATE_HEADER_DIR}",
            str(src),
            "-o",
            str(tmp_path / "t"),
        ],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
