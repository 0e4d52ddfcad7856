"""Smoke test of the benchmark suite (bench/suite.py): it runs end to end on tiny sizes and reports every row.

Only that every figure is there, finite and positive; never a timing (the machine is shared). Marked slow: the
fixed costs (ten process start-ups, pyins' numba compilation, three real-time flights and two at 2×) take 40–65 s on the
shared 2-core machine at load averages 6–9, over the 60 s budget of ``make test``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from companion.analysis.data import paths

ROOT = Path(__file__).resolve().parents[1]
ROWS = ("1a", "1b", "2a", "2b", "3a", "3b", "4a", "4b", "5a", "5b", "6", "7a", "7b", "8", "9", "10a", "10b", "10c",
        "10d")
TINY = {
    "repeat": 1, "core_s": 10, "replay_min": 0.2, "latency_s": 4, "latency_after_s": 1, "camera_frames": 15,
    "camera_repeat": 1, "resources_s": 2, "resources_warmup_s": 3, "peer_s": 46, "vision_s": 6, "vision_speedup": 2,
    "process_s": 5, "process_peer_s": 2, "batch_logs": 3, "batch_s": 5,
}  # fmt: skip


def _positive(x: object) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_suite_quick_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "suite.py"), "--quick", "--json", str(out), *sets],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("Machine: ") and "| # | measurement |" in r.stdout, r.stdout[:2000]
    doc = json.loads(out.read_text())
    assert doc["quick"] is True and doc["sizes"]["peer_s"] == TINY["peer_s"]
    assert doc["machine"]["cores"] >= 1 and doc["machine"]["cpu"]
    rows = {row["id"]: row for row in doc["rows"]}
    assert set(rows) == set(ROWS), sorted(rows)
    have_drive = paths.find("rtk_drive", "imu_1934.csv") is not None
    for id_ in ROWS:
        row = rows[id_]
        if id_ == "6" and not have_drive:
            assert row["figure"] is None and "not run" in row["notes"]
            continue
        fig = row["figure"] if isinstance(row["figure"], list) else [row["figure"]]
        assert fig and all(_positive(x) for x in fig), row
        assert row["unit"], row
        if row["baseline"] is not None:
            assert _positive(row["baseline_figure"]) and _positive(row["ratio"]), row
    assert doc["results"]["resources"]["rss_growth_mb"] is not None
    assert math.isfinite(doc["results"]["resources"]["rss_growth_mb"])
