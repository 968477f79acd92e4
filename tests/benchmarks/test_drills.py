"""benchmarks/drills.py in miniature: two cells of the fault matrix, through its real command line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
KEYS = {"fault", "when", "transport", "topology", "detected_s", "bound_s", "survived", "trace_equal", "orphans"}


@pytest.mark.timeout(600)
def test_two_cells_of_the_fault_matrix(tmp_path):
    cells = "kill/ckpt_step/tcp/pair,coordinator/before_ckpt/ipc/pair"
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "drills.py"), "--cells", cells,
                        "--work", str(tmp_path)], capture_output=True, text=True, timeout=540, cwd=ROOT)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    lines = p.stdout.strip().splitlines()
    out = json.loads(lines[-1])
    assert [(c["fault"], c["when"], c["transport"], c["topology"]) for c in out["cells"]] == \
        [("kill", "ckpt_step", "tcp", "pair"), ("coordinator", "before_ckpt", "ipc", "pair")]
    kill, coord = out["cells"]
    for cell in out["cells"]:
        assert KEYS <= set(cell), cell
        assert cell["survived"] and cell["trace_equal"] and cell["orphans"] == 0, cell
    # a killed peer is seen within its bound and costs exactly one restart
    assert kill["detected"] and 0 <= kill["detected_s"] <= kill["bound_s"] == 1.0, kill
    assert kill["restarts"] == 1 and kill["rc"] == [0]
    # the launcher SIGKILLed before any checkpoint: --resume starts over and ends equal to the clean run
    assert coord["detected_s"] is None and coord["bound_s"] is None
    assert coord["rc"] == [-9, 0], coord
    assert any(line.startswith("toy   kill") for line in lines)  # the table came before the JSON
