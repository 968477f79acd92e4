"""The console, the plain log lines, the launch summary and `coteach plot` show the scalars the run's
task declares (coteach/tasks/scalars.py), not flow's: flow's output is what it was."""
from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from coteach.runtime.local import RunResult
from coteach.runtime.run_dir import create_run_dir
from coteach.runtime.schedule import StepPlan
from launcher.console import ConsoleState, render
from launcher.launch import PlainLog, summary

PLAN = StepPlan(4, 0, 0.84, 0.05, 3.2e-4)
RECORDS = {
    "flow": {"loss": 1.5, "loss_ph": 1.4, "loss_sm": 0.02, "loss_ss": 0.003, "occluded": 0.125, "filtered": 0.25,
             "disagreement": 0.0421},
    "stereo": {"loss": 1.5, "loss_ph": 1.4, "loss_sm": 0.02, "loss_ss": 0.003, "occluded": 0.125, "filtered": 0.25,
               "disagreement": 0.0421},
    "toy": {"loss": 1.5, "kept": 0.375},
    "unregistered": {"loss": 1.5, "accuracy": 0.5},
}
COLUMNS = {  # after peer, status, pid, core, device
    "flow": ["loss", "ph", "sm", "ss", "step s", "occluded", "filtered", "disagree"],
    "stereo": ["loss", "ph", "sm", "ss", "step s", "occluded", "filtered", "disagree"],
    "toy": ["loss", "step s", "kept"],
    "unregistered": ["loss", "step s"],
}


def record(task: str, peer: int = 0, step: int = 4) -> dict:
    return {"step": step, "epoch": 0, "peer": peer, "R": 0.84, "lambda2": 0.05, "lr": 3.2e-4, "step_time_s": 0.5,
            **RECORDS[task]}


@pytest.mark.parametrize("task", sorted(COLUMNS))
def test_console_columns_are_the_task_s_scalars(task):
    state = ConsoleState(header={"task": task, "run_id": "r"}, read_cores=False)
    state.on_start(0, 10)
    state.on_peers([{"rank": 0, "pid": 1, "host": "h", "device": "cpu"}])
    state.on_step(PLAN, [record(task)])
    console = Console(record=True, width=200, color_system=None)
    console.print(render(state))
    lines = console.export_text().splitlines()
    head = next(line for line in lines if line.split()[:2] == ["peer", "status"])
    assert " ".join(head.split()[5:]) == " ".join(COLUMNS[task]), head
    row = next(line for line in lines if line.split()[:2] == ["0", "running"]).split()
    want = {"flow": ["1.5000", "1.4000", "0.0200", "0.0030", "0.50", "12.5%", "25.0%", "0.0421"],
            "stereo": ["1.5000", "1.4000", "0.0200", "0.0030", "0.50", "12.5%", "25.0%", "0.0421"],
            "toy": ["1.5000", "0.50", "37.5%"], "unregistered": ["1.5000", "0.50"]}[task]
    assert row[5:] == want, row


@pytest.mark.parametrize("task, line", [
    ("flow", "p0=1.5000(ph 1.400 sm 0.020 ss 0.003) p1=1.5000(ph 1.400 sm 0.020 ss 0.003)"),
    ("stereo", "p0=1.5000(ph 1.400 sm 0.020 ss 0.003) p1=1.5000(ph 1.400 sm 0.020 ss 0.003)"),
    ("toy", "p0=1.5000 p1=1.5000"),
])
def test_plain_lines_and_the_summary_name_the_task_s_loss_parts(tmp_path, task, line):
    out = io.StringIO()
    log = PlainLog(stream=out, task=task)
    log.on_start(0, 10)
    log.on_step(PLAN, [record(task, 0), record(task, 1)])
    assert out.getvalue().splitlines()[-1] == (
        f"step 5/10 epoch 0 R=0.840 lambda2=0.050 lr=3.20e-04 {line}")
    lines, status = summary(RunResult(steps_done=5, final=[record(task)], wall_s=1.0), tmp_path, "resume", task, 0)
    parts = {"flow": " (ph 1.4000 sm 0.0200 ss 0.0030)", "stereo": " (ph 1.4000 sm 0.0200 ss 0.0030)", "toy": ""}[task]
    assert status == 0 and lines[1] == "  peer 0: loss 1.5000" + parts


@pytest.mark.parametrize("task, pngs", [
    ("flow", ["losses", "schedule", "occlusion", "disagreement"]),
    ("stereo", ["losses", "schedule", "occlusion", "disagreement"]),
    ("toy", ["losses", "schedule", "kept"]),
    ("unregistered", ["losses", "schedule"]),
])
def test_plot_draws_the_task_s_plots(tmp_path, capsys, task, pngs):
    from launcher import plot

    run = tmp_path / "run"
    create_run_dir(run, "task: x\n", task, "h")
    (run / "metrics.jsonl").write_text("".join(json.dumps(record(task, p, s)) + "\n" for s in range(3) for p in range(2)))
    names = [name for name, _, _ in plot.plots_of(task, plot.read_records(run))]
    assert names == pngs
    if task == "stereo":
        assert [k for k, _ in plot.plots_of(task, [])[0][2]] == ["loss", "loss_ph", "loss_sm", "loss_ss"]
    if task == "unregistered":
        assert [k for k, _ in plot.plots_of(task, plot.read_records(run))[0][2]] == ["accuracy", "loss"]
    assert plot.plot(type("A", (), {"run_dir": str(run), "out": None})()) == 0
    assert f"{len(pngs)} plots" in capsys.readouterr().out
    assert sorted(p.stem for p in Path(run / "plots").glob("*.png")) == sorted(pngs)
