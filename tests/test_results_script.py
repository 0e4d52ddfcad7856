"""bench/results.py: the measured tables of docs/results.md are rendered from run outputs, in place."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def results():
    spec = importlib.util.spec_from_file_location("bench_results", ROOT / "bench" / "results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_marked_table_is_in_the_document(results) -> None:
    doc = (ROOT / "docs" / "results.md").read_text()
    for name in ("rtk", "euroc", "dataflash", "vision_window"):
        block = re.search(rf"<!-- results:{name} -->\n(.*?)\n<!-- /results:{name} -->", doc, re.S)
        assert block and block.group(1).startswith("| "), name


def test_a_table_is_replaced_and_the_prose_kept(results) -> None:
    doc = "intro\n<!-- results:euroc -->\n| old |\n<!-- /results:euroc -->\nafter\n"
    m = {"runs": [{"name": "ours, vision", "heading_rms_deg": 1.381, "roll_rms_deg": 0.3, "pitch_rms_deg": 0.15,
                   "heading_nees_mean": 0.676, "heading_nees_frac_below_chi2_95": 1.0, "runtime_s": 2.8},
                  {"name": "pyins (GPS position)", "heading_rms_deg": 48.73, "roll_rms_deg": 0.43,
                   "pitch_rms_deg": 0.35, "heading_nees_mean": 37.8, "heading_nees_frac_below_chi2_95": 0.0,
                   "runtime_s": 58.2}]}  # fmt: skip
    new = results.replace_tables(doc, {"euroc": results.euroc_table(m)})
    assert new.startswith("intro\n<!-- results:euroc -->\n| run |") and new.endswith("<!-- /results:euroc -->\nafter\n")
    assert "| ours, GPS + vision (single pair) | **1.38°** | 0.30° | 0.15° | 0.68 | 100% | 2.8 s |" in new
    assert "| pyins, GPS position | 48.7° | 0.43° | 0.35° | 37.8 | 0% | 58 s |" in new
    mc = {"heading_rms_deg_per_run": [1.2, 0.9, 1.6, 1.0], "heading_anees": 1.1, "heading_anees_bounds_95": [0.5, 1.7]}
    table = results.euroc_table({**m, "monte_carlo_by_mode": {"window": mc}})
    assert table.endswith("| window, 4 runs | 1.10° | 1.60° | 3 of 4 | 1.10 (inside [0.50, 1.70]) |")
    with pytest.raises(SystemExit, match="no <!-- results:rtk -->"):
        results.replace_tables(doc, {"rtk": "| x |"})
