"""bench/run_all.py: figures beside their same-run peers in docs/BENCHMARKS.md; one bench rerun, others kept."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load_run_all():
    spec = importlib.util.spec_from_file_location("run_all_under_test", ROOT / "bench" / "run_all.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_report_written_and_updated_one_bench_at_a_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_all = _load_run_all()
    bench = tmp_path / "bench"
    bench.mkdir()
    row = {"name": "decode", "value": 2.0, "unit": "us", "peer": "cantools", "peer_value": 5.0, "better": "lower",
           "ratio": 2.5, "target": "< 3 us", "note": ""}
    (bench / "bench_alpha.py").write_text(f"print('alpha detail')\nprint('FIGURE ' + {json.dumps(json.dumps(row))})\n"
                                          "print('bench_alpha: 2.5x faster than cantools')\n")
    (bench / "bench_beta.py").write_text("import sys\nprint('beta went wrong')\nsys.exit(3)\n")
    for name, value in (("BENCH_DIR", bench), ("ROOT", tmp_path), ("DOC", tmp_path / "docs" / "BENCHMARKS.md"),
                        ("RESULTS", tmp_path / "docs" / "benchmarks.json")):
        monkeypatch.setattr(run_all, name, value)
    (tmp_path / "docs").mkdir()
    assert run_all.main(["bench_alpha"]) == 0
    doc = (tmp_path / "docs" / "BENCHMARKS.md").read_text()
    assert "| decode | 2 us | cantools | 5 us | 2.50x | < 3 us |" in doc
    assert "bench_alpha: 2.5x faster than cantools" in doc and "cores usable" in doc
    assert "## bench_beta\n\nNot yet measured in this checkout" in doc
    assert run_all.main(["bench_beta"]) == 1
    doc = (tmp_path / "docs" / "BENCHMARKS.md").read_text()
    assert "| decode | 2 us |" in doc  # alpha's last result kept
    assert "**exited with code 3**" in doc and "beta went wrong" in doc
    assert run_all.main(["bench_gamma"]) == 2


def test_figure_ratio_is_better_than_one_when_ours_wins(capsys: pytest.CaptureFixture[str]) -> None:
    import sys

    sys.path.insert(0, str(ROOT))
    try:
        from bench.figures import figure
    finally:
        sys.path.remove(str(ROOT))
    assert figure("t", 2.0, "us", "peer", 6.0)["ratio"] == pytest.approx(3.0)
    assert figure("rate", 10.0, "1/s", "peer", 5.0, better="higher")["ratio"] == pytest.approx(2.0)
    assert capsys.readouterr().out.count("FIGURE {") == 2
