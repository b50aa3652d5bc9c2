"""Result records: every figure with its unit, the settings, the git revision, the machine.

A benchmark row builds a :class:`Result`, adds figures (``add``) and goal checks (``goal``),
and :meth:`Result.write` puts ``bench/results/<name>.json`` next to its PNGs. The git revision
is read from ``.git`` directly (no git process), as ``bench/bench_decode.py`` does.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .meta import REPO, cpu_model, git_revision

RESULTS_DIR = REPO / "bench" / "results"
SCHEMA = "solenoid-bench/result/v1"


def machine() -> dict:
    """The machine the figures come from; the load average says how shared it was."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "loadavg_1_5_15": load,
    }


def _clean(obj: Any) -> Any:
    """JSON-safe: numpy scalars/arrays to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def q(value: Any, unit: str) -> dict:
    """A quantity: ``{"value": v, "unit": u}``."""
    return {"value": value, "unit": unit}


@dataclass
class Result:
    """One sub-benchmark's record (``bench/results/<name>.json``)."""

    name: str
    title: str
    paper: str = ""
    mode: str = "full"
    settings: dict = field(default_factory=dict)
    figures: list = field(default_factory=list)
    goals: list = field(default_factory=list)
    series: dict = field(default_factory=dict)
    pngs: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    started_ns: int = field(default_factory=time.time_ns)
    machine_start: dict = field(default_factory=machine)

    def add(self, name: str, value: Any, unit: str, description: str = "", **tags: Any) -> dict:
        """A figure: a named number with its unit (and tags such as variant, nonideal)."""
        rec = {"name": name, "value": value, "unit": unit, "description": description, **tags}
        self.figures.append(rec)
        return rec

    def goal(
        self,
        row: str,
        measured: Any,
        unit: str,
        goal: str,
        met: bool | None,
        *,
        limit: float | None = None,
        paper: str = "",
        limited_by: str = "",
        **tags: Any,
    ) -> dict:
        """A goal check: measured value (with unit) against the goal text; ``met`` None = not measurable."""
        rec = {
            "row": row,
            "measured": measured,
            "unit": unit,
            "goal": goal,
            "limit": limit,
            "met": None if met is None else bool(met),
            "paper": paper,
            "limited_by": limited_by,
            **tags,
        }
        self.goals.append(rec)
        return rec

    def note(self, text: str) -> None:
        self.notes.append(text)

    def to_dict(self) -> dict:
        return _clean(
            {
                "schema": SCHEMA,
                "benchmark": self.name,
                "title": self.title,
                "paper": self.paper,
                "mode": self.mode,
                "git_rev": git_revision(),
                "cpu_model": cpu_model(),
                "machine": self.machine_start,
                "machine_end": machine(),
                "started_unix_s": self.started_ns / 1e9,
                "wall_s": (time.time_ns() - self.started_ns) / 1e9,
                "settings": self.settings,
                "figures": self.figures,
                "goals": self.goals,
                "series": self.series,
                "pngs": self.pngs,
                "notes": self.notes,
            }
        )

    def write(self, out_dir: Path = RESULTS_DIR) -> Path:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"{self.name}.json"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n")
        os.replace(tmp, path)
        return path
