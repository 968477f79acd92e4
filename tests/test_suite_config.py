"""The suite's own settings (pyproject.toml): a skip names itself and its reason in the summary, and a
stuck test fails after its timeout instead of hanging CI."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest(tmp_path: Path, source: str) -> subprocess.CompletedProcess:
    (tmp_path / "test_sample.py").write_text(source)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-c", str(ROOT / "pyproject.toml"),
                           "--rootdir", str(tmp_path), "-p", "no:cacheprovider", str(tmp_path / "test_sample.py")],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_a_skip_is_reported_with_its_reason_in_the_summary(tmp_path):
    p = _pytest(tmp_path, "import pytest\n\ndef test_x():\n    pytest.skip('no real samples here')\n")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "SKIPPED [1] test_sample.py:4: no real samples here" in p.stdout, p.stdout


def test_a_stuck_test_fails_after_its_timeout(tmp_path):
    p = _pytest(tmp_path, "import time\nimport pytest\n\n@pytest.mark.timeout(2)\n"
                          "def test_stuck():\n    time.sleep(60)\n")
    assert p.returncode == 1, p.stdout + p.stderr
    assert "Timeout" in p.stdout and "1 failed" in p.stdout, p.stdout


def test_the_fast_tier_leaves_out_the_slow_tests_and_the_slow_tier_runs_them(tmp_path):
    source = ("import pytest\n\ndef test_quick():\n    pass\n\n@pytest.mark.slow\ndef test_long():\n    pass\n")
    (tmp_path / "test_sample.py").write_text(source)
    for marker, summary in (("not slow", "1 passed, 1 deselected"), ("slow", "1 passed, 1 deselected")):
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", marker, "-c", str(ROOT / "pyproject.toml"),
                            "--rootdir", str(tmp_path), "-p", "no:cacheprovider", "-W", "error::pytest.PytestUnknownMarkWarning",
                            str(tmp_path / "test_sample.py")], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert p.returncode == 0 and summary in p.stdout, p.stdout + p.stderr
    makefile = (ROOT / "Makefile").read_text()
    assert '-m "not slow"' in makefile.split("\ntest:")[1].split("\n\n")[0]
    ci = [line.split("#")[0].strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert "make test" in ci and "make test-slow" in ci
