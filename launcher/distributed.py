"""The distributed runtime as ``coteach launch`` starts it on one host: the coordinator in this
process, one supervised peer process per network, over ipc (a 0700 folder) or tcp loopback."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

from coteach.config import Config
from coteach.runtime.coordinator import Coordinator, RunFailed
from coteach.runtime.local import RunObserver, RunResult
from coteach.runtime.run_dir import RunInfo
from coteach.runtime.sockets import connect_address, free_tcp_port, private_ipc_dir
from coteach.runtime.supervisor import LocalSupervisor
from coteach.runtime.task import Task


def worker_command(connect: str, rank: int, run_dir: Path, task: str, cfg: Config) -> list[str]:
    rt = cfg.run.runtime
    return [sys.executable, "-m", "launcher.worker", "--connect", connect, "--rank", str(rank),
            "--run-dir", str(run_dir), "--task", task,
            "--join-timeout", str(rt.join_timeout_s), "--heartbeat-ivl", str(rt.heartbeat_ivl_s),
            "--heartbeat-timeout", str(rt.heartbeat_timeout_s)]


def launch_distributed(cfg: Config, task: Task, run_dir: Path, info: RunInfo, *, steps: int | None,
                       resume: bool, observer: RunObserver) -> RunResult:
    rt = cfg.run.runtime
    ipc_dir = None
    if rt.bind:
        bind = rt.bind
    elif rt.transport == "ipc":
        ipc_dir = private_ipc_dir()
        bind = f"ipc://{ipc_dir}/coordinator"
    else:
        bind = f"tcp://127.0.0.1:{free_tcp_port()}"
    coordinator = Coordinator(task, cfg.run, run_dir, run_id=info.run_id, config_text=cfg.yaml_text(),
                              bind=bind, observer=observer, telemetry_bind=rt.telemetry_bind)
    connect = connect_address(coordinator.endpoint)
    supervisor = LocalSupervisor(rt.peers, lambda r: worker_command(connect, r, run_dir.resolve(), cfg.task, cfg),
                                 log_dir=str(run_dir / "logs"))
    coordinator.supervisor = supervisor
    observer.on_event(f"coordinator at {coordinator.endpoint}; starting {rt.peers} peers (logs in {run_dir / 'logs'})")
    try:
        supervisor.start()
        return coordinator.train(steps=steps, resume=resume)
    finally:
        supervisor.shutdown()
        coordinator.close()
        if ipc_dir is not None:
            shutil.rmtree(ipc_dir, ignore_errors=True)


__all__ = ["launch_distributed", "RunFailed"]
