"""Run one of the repository's stand-alone benchmark scripts (``bench/bench_*.py``) in this process.

``python -m solenoid_bench._script SCRIPT ENTRY ARGS_JSON`` loads ``SCRIPT`` as a module, points
its ``git_revision``/``_git_rev`` helper (if it has one) at :func:`solenoid_bench.meta.git_revision`
(which reads ``.git`` instead of running git), and calls ``ENTRY`` with ``ARGS_JSON``: a list is
passed as ``argv``, an object as keyword arguments. The scripts are used as they are; the bench runs
each in its own interpreter so that CPU pinning and thread settings stay theirs.
"""

from __future__ import annotations

import os

# Before numpy can be imported by anything: one thread per benchmark (bench_kernel.py does the same).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import importlib.util  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from solenoid_bench.meta import git_revision  # noqa: E402


def main(argv: list[str]) -> int:
    script, entry, args = Path(argv[0]), argv[1], json.loads(argv[2])
    spec = importlib.util.spec_from_file_location(script.stem, script)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{script}: not a loadable Python file")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[script.stem] = mod
    spec.loader.exec_module(mod)
    for name in ("git_revision", "_git_rev"):
        if hasattr(mod, name):
            setattr(mod, name, git_revision)
    fn = getattr(mod, entry)
    rc = fn(args) if isinstance(args, list) else fn(**args)
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
