"""``coteach launch`` and ``coteach coordinator``: resolve the config, open the run folder, run the chosen
runtime (the coordinator alone for ``coordinator``), summarise."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from coteach.config import Config, load_config
from coteach.runtime.config import ConfigError
from coteach.runtime.local import LocalRuntime, RunObserver, RunResult
from coteach.runtime.run_dir import RunInfo, create_run_dir, default_run_dir, open_run_dir
from coteach.runtime.schedule import StepPlan


class PlainLog(RunObserver):
    """One line per step (or every ``every`` steps) on stdout; used with --no-live or without a tty."""

    def __init__(self, every: int = 1, stream=None):
        self.every = max(1, every)
        self.stream = stream or sys.stdout
        self.t0 = time.perf_counter()

    def on_start(self, first_step: int, last_step: int) -> None:
        self.first, self.last = first_step, last_step
        print(f"training steps {first_step}..{last_step - 1}", file=self.stream, flush=True)

    def on_step(self, plan: StepPlan, records: Sequence[dict]) -> None:
        if (plan.step + 1) % self.every and plan.step + 1 != self.last:
            return
        losses = " ".join(
            f"p{r['peer']}={r['loss']:.4f}(ph {r.get('loss_ph', 0):.3f} sm {r.get('loss_sm', 0):.3f} "
            f"ss {r.get('loss_ss', 0):.3f})" for r in records)
        print(f"step {plan.step + 1}/{self.last} epoch {plan.epoch} R={plan.R:.3f} "
              f"lambda2={plan.lambda2:.3f} lr={plan.lr:.2e} {losses}", file=self.stream, flush=True)

    def on_event(self, text: str) -> None:
        print(f"[event] {text}", file=self.stream, flush=True)


def resolve_config(args: argparse.Namespace) -> tuple[Config, Path, bool]:
    """The config of this launch and its run folder; with --resume, the run's own config."""
    overrides = list(args.overrides)
    if getattr(args, "peers", None) is not None:
        overrides.append(f"runtime.peers={args.peers}")
    if getattr(args, "topology", None):
        overrides.append(f"runtime.topology={args.topology}")
    if getattr(args, "runtime", None):
        overrides.append(f"runtime.kind={args.runtime}")
    if args.resume:
        info, cfg_path = open_run_dir(args.resume)
        cfg = load_config(str(cfg_path), overrides)
        if cfg.config_hash() != info.config_hash:
            raise ConfigError(
                f"--resume {args.resume}: the overrides change the computation (config hash "
                f"{cfg.config_hash()} != {info.config_hash}); only runtime placement may change on resume")
        return cfg, Path(args.resume), True
    if not args.config:
        raise ConfigError(f"{getattr(args, 'command', None) or 'launch'}: --config is required "
                          f"(e.g. --config configs/demo.yaml) unless --resume is given")
    cfg = load_config(args.config, overrides)
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(args.config)
    return cfg, run_dir, False


def open_run(args: argparse.Namespace) -> tuple[Config, Path, bool, RunInfo]:
    """Resolve the config and create (or, with --resume, open) the run folder."""
    cfg, run_dir, resume = resolve_config(args)
    rt = cfg.run.runtime
    if rt.curve and (rt.kind == "distributed" or getattr(args, "command", None) == "coordinator"):
        from coteach.runtime.security import load_allowlist, load_server_keys

        load_server_keys(rt.keys_dir or "")  # a missing key is an error before the run folder exists
        load_allowlist(rt.keys_dir or "").for_peers(rt.peers)
    if not resume:
        info = create_run_dir(run_dir, cfg.yaml_text(), cfg.task, cfg.config_hash())
    else:
        info, _ = open_run_dir(run_dir)
    return cfg, run_dir, resume, info


def report(result: RunResult, run_dir: Path, resume_cmd: str) -> int:
    """The summary lines of a finished (or interrupted) run; its exit status."""
    print(f"coteach: {'interrupted' if result.interrupted else 'done'} after {result.steps_done} steps "
          f"in {result.wall_s:.1f} s; metrics {run_dir / 'metrics.jsonl'}", flush=True)
    for r in result.final:
        print(f"  peer {r['peer']}: loss {r['loss']:.4f}", flush=True)
    if result.checkpoint is not None:
        print(f"  checkpoint: {result.checkpoint}", flush=True)
    if result.interrupted:
        print(f"  resume with: {resume_cmd}", flush=True)
        return 130
    return 0


def launch(args: argparse.Namespace) -> int:
    cfg, run_dir, resume, info = open_run(args)
    rt = cfg.run.runtime
    print(f"coteach: run folder {run_dir} (run {info.run_id}, task {cfg.task}, runtime {rt.kind}, "
          f"{rt.peers} peers, topology {rt.topology})", flush=True)
    task = cfg.entry.build(cfg.task_config, cfg.run)
    observer = PlainLog()
    if rt.kind == "local":
        runtime = LocalRuntime(task, cfg.run, run_dir, run_id=info.run_id, config_hash=info.config_hash,
                               observer=observer)
        result = runtime.train(steps=args.steps, resume=resume)
    else:
        from launcher.distributed import launch_distributed

        result = launch_distributed(cfg, task, run_dir, info, steps=args.steps, resume=resume, observer=observer)
    return report(result, run_dir, f"coteach launch --resume {run_dir}")


def coordinate(args: argparse.Namespace) -> int:
    """``coteach coordinator``: the coordinator alone; peers join with ``coteach worker --connect``."""
    from launcher.distributed import launch_distributed

    cfg, run_dir, resume, info = open_run(args)
    rt = cfg.run.runtime
    print(f"coteach: run folder {run_dir} (run {info.run_id}, task {cfg.task}, coordinator only, "
          f"{rt.peers} peers, topology {rt.topology}, CURVE {'on' if rt.curve else 'off'})", flush=True)
    task = cfg.entry.build(cfg.task_config, cfg.run)
    result = launch_distributed(cfg, task, run_dir, info, steps=args.steps, resume=resume,
                                observer=PlainLog(), local_peers=False, bind=args.bind)
    return report(result, run_dir, f"coteach coordinator --resume {run_dir} --bind {args.bind}")
