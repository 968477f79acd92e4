"""Slurm: the mapping from a job's variables to each node's torchrun arguments (launcher/slurm.py), and a
real ``sbatch`` of cluster/slurm/coteach.sbatch with a kill drill where a Slurm cluster answers here."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from launcher.errors import UsageError
from launcher.slurm import expand_nodelist, slurm_node
from tests.launcher.procs import COTEACH, FAST, ROOT, TOY, assert_none_left, trace

SBATCH = ROOT / "cluster" / "slurm" / "coteach.sbatch"
STEPS = 20


def job(nodes: str, node_id: int, count: int | None = None) -> dict[str, str]:
    env = {"SLURM_JOB_ID": "4242", "SLURM_JOB_NODELIST": nodes, "SLURM_NODEID": str(node_id)}
    if count is not None:
        env["SLURM_JOB_NUM_NODES"] = str(count)
    return env


@pytest.mark.parametrize("text, hosts", [
    ("vm", ["vm"]),
    ("a,b", ["a", "b"]),
    ("node[01-03,07]", ["node01", "node02", "node03", "node07"]),
    ("gpu[9-11],cpu5", ["gpu9", "gpu10", "gpu11", "cpu5"]),
    ("rack[1-2]-n[1,3]", ["rack1-n1", "rack1-n3", "rack2-n1", "rack2-n3"]),
])
def test_nodelists_expand_in_order(text, hosts):
    assert expand_nodelist(text) == hosts


def test_a_bad_nodelist_is_one_line():
    with pytest.raises(UsageError, match=r"cannot read the range 'x-2'"):
        expand_nodelist("node[x-2]")


def test_one_node_runs_the_whole_gang_standalone():
    node = slurm_node(job("vm", 0, 1), peers=2)
    assert node.processes == 3 and node.torchrun_args() == ["--standalone", "--nproc-per-node", "3"]


def test_nodes_share_the_gang_and_meet_at_the_first_host():
    # 2 peers + the coordinator over 2 nodes: 2 processes on the first, 1 on the second
    first, second = (slurm_node(job("node[07-08]", i, 2), peers=2) for i in range(2))
    assert (first.processes, second.processes) == (2, 1)
    for node in (first, second):
        assert node.torchrun_args(29500) == [
            "--nnodes", "2", "--nproc-per-node", str(node.processes), "--rdzv-backend", "c10d",
            "--rdzv-endpoint", "node07:29500", "--rdzv-id", "coteach-4242"]  # the same id after a requeue
    shares = [slurm_node(job("n[1-3]", i), peers=7).processes for i in range(3)]
    assert shares == [3, 3, 2] and sum(shares) == 8


def test_slurm_errors_are_one_line():
    with pytest.raises(UsageError, match=r"not inside a Slurm job \(SLURM_JOB_ID, SLURM_NODEID not set\)"):
        slurm_node({"SLURM_JOB_NODELIST": "vm"}, peers=2)
    with pytest.raises(UsageError, match="4 nodes for a gang of 3 processes"):
        slurm_node(job("n[1-4]", 0), peers=2)
    with pytest.raises(UsageError, match="says 3 nodes and node 0, but SLURM_JOB_NODELIST lists 2"):
        slurm_node(job("a,b", 0, 3), peers=2)


def test_the_module_prints_one_argument_per_line_and_exits_2_outside_slurm():
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    done = subprocess.run([sys.executable, "-m", "launcher.slurm", "--peers", "2"], capture_output=True, text=True,
                          timeout=60, cwd=ROOT, env=dict(env, **job("h[1-2]", 1, 2)))
    assert done.returncode == 0 and done.stdout.splitlines()[:4] == ["--nnodes", "2", "--nproc-per-node", "1"]
    outside = subprocess.run([sys.executable, "-m", "launcher.slurm", "--peers", "2"], capture_output=True,
                             text=True, timeout=60, cwd=ROOT, env=env)
    assert outside.returncode == 2 and outside.stderr.count("\n") == 1 and "not inside a Slurm job" in outside.stderr


def _slurm_here() -> str | None:
    """Why no real job can run here, or None where an idle Slurm node answers."""
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return "Slurm is not installed here (no sbatch/sinfo): the mapping above is what is tested"
    try:
        info = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer within 20 s (no slurmctld running)"
    if info.returncode != 0 or not any(s.strip() in ("idle", "mix") for s in info.stdout.split()):
        return f"no idle Slurm node here (sinfo: {(info.stdout + info.stderr).strip()[:200] or info.returncode})"
    return None



def test_the_job_asks_for_sigterm_ahead_of_its_time_limit():
    """Slurm then SIGTERMs the gang (torchrun passes it on) while there is time to finish the step and
    checkpoint it; at the limit itself it would SIGKILL after KillWait (30 s by default)."""
    found = re.findall(r"^#SBATCH --signal=TERM@(\d+)$", SBATCH.read_text(encoding="utf-8"), re.M)
    assert found and int(found[0]) >= 60, found


def test_sbatch_with_a_kill_drill_equals_the_fault_free_launch(tmp_path):
    why = _slurm_here()
    if why:
        pytest.skip(why)
    ref = tmp_path / "ref"
    done = subprocess.run([*COTEACH, "launch", "--config", TOY, "--run-dir", str(ref), "--steps", str(STEPS),
                           "--no-live"], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    out = tmp_path / "job.log"
    env = dict(os.environ, COTEACH_PYTHON=sys.executable, COTEACH_MAX_RESTARTS="1")
    job_run = subprocess.run(["sbatch", "--wait", "--cpus-per-task=1", "-o", str(out), str(SBATCH), TOY, "2",
                              str(tmp_path / "run"), "--steps", str(STEPS), "--set", "runtime.checkpoint_every=5",
                              "--set", "runtime.faults=[kill:1:12]", *FAST],
                             capture_output=True, text=True, timeout=280, cwd=ROOT, env=env)
    log = out.read_text(errors="replace") if out.exists() else ""
    assert job_run.returncode == 0, job_run.stdout + job_run.stderr + log[-4000:]
    assert "fault drill kill at step 12" in log and "gang 1 of 3 processes: coordinator + 2 peers, continuing" in log, log[-4000:]
    assert trace(tmp_path / "run") == trace(ref)
    assert_none_left(str(tmp_path))
