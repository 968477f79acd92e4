"""The `coteach` command as a user meets it: runs, run folders, one-line errors with exit status 2."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--set", "model.channels=[8,16,24]", "--set", "model.decoder_channels=[16,16,16,8,8]",
         "--set", "data.synthetic.height=32", "--set", "data.synthetic.width=48", "--set", "batch_size=2"]


def coteach(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_local_launch_writes_the_run_folder(tmp_path):
    run = tmp_path / "run"
    p = coteach("launch", "--runtime", "local", "--config", "configs/demo.yaml", "--steps", "3",
                "--run-dir", str(run), "--no-live", *SMALL)
    assert p.returncode == 0, p.stderr
    assert f"run folder {run}" in p.stdout
    resolved = yaml.safe_load((run / "config.yaml").read_text())
    assert resolved["model"]["channels"] == [8, 16, 24] and resolved["runtime"]["kind"] == "local"
    assert resolved["schedule"]["tau"] == 0.8  # defaults are written out too
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(recs) == 6
    for key in ("step", "epoch", "peer", "loss", "loss_ph", "loss_sm", "loss_ss", "R", "lambda2", "lr",
                "step_time_s"):
        assert key in recs[0], key
    assert (run / "checkpoints" / "latest.json").exists()
    again = coteach("launch", "--runtime", "local", "--config", "configs/demo.yaml", "--steps", "1",
                    "--run-dir", str(run), *SMALL)
    assert again.returncode == 2 and "already holds a run" in again.stderr


@pytest.mark.parametrize("args, message", [
    (["--config", "nope.yaml"], "nope.yaml: config file not found"),
    (["--config", "configs/demo.yaml", "--set", "model.fmm=maybe"], "model.fmm: expected true or false, got 'maybe'"),
    (["--config", "configs/demo.yaml", "--set", "runtime.topology=star"], "runtime.topology"),
    (["--config", "configs/demo.yaml", "--set", "modle.fmm=true"], "modle: unknown section"),
    (["--config", "configs/demo.yaml", "--set", "schedule.tau=3"], "schedule.tau: 3.0 is out of range"),
    (["--config", "configs/demo.yaml", "--peers", "3"], "'pair' needs exactly 2 peers"),
    (["--config", "configs/demo.yaml", "--set", "runtime.faults=[explode:0:1]"], "runtime.faults"),
    (["--resume", "/nonexistent/run"], "not a coteach run folder"),
])
def test_errors_are_one_line_with_status_2(tmp_path, args, message):
    p = coteach("launch", "--run-dir", str(tmp_path / "r"), *args)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], p.stderr


def test_bad_yaml_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: {fmm: true\n")
    p = coteach("launch", "--config", str(bad))
    assert p.returncode == 2 and "not valid YAML" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("sub", ["launch", "worker", "coordinator", "keys"])
def test_help(sub):
    p = coteach(sub, "--help", timeout=60)
    assert p.returncode == 0 and "usage" in p.stdout


def test_tensorboard_logging(tmp_path):
    pytest.importorskip("tensorboard", reason="the optional tensorboard package is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "tb"
    p = coteach("launch", "--runtime", "local", "--config", "configs/demo.yaml", "--steps", "2",
                "--run-dir", str(run), "--no-live", "--tensorboard", *SMALL)
    assert p.returncode == 0, p.stderr
    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"peer0/loss", "peer1/loss_ph", "schedule/R"} <= set(tags)
    assert [e.step for e in acc.Scalars("peer0/loss")] == [1, 2]


def test_a_missing_dataset_fails_before_the_run_folder_exists(tmp_path):
    run = tmp_path / "run"
    p = coteach("launch", "--config", "configs/video.yaml", "--set", f"data.root={tmp_path / 'no_frames'}",
                "--run-dir", str(run), "--no-live")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no_frames" in lines[0] and "frame folder" in lines[0], p.stderr
    assert not run.exists()
