"""``coteach launch``: resolve the config, open the run folder, run the chosen runtime, summarise."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from coteach.config import Config, load_config
from coteach.runtime.config import ConfigError
from coteach.runtime.local import LocalRuntime, RunObserver
from coteach.runtime.run_dir import create_run_dir, default_run_dir, open_run_dir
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
        raise ConfigError("launch: --config is required (e.g. --config configs/demo.yaml) unless --resume is given")
    cfg = load_config(args.config, overrides)
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(args.config)
    return cfg, run_dir, False


def launch(args: argparse.Namespace) -> int:
    cfg, run_dir, resume = resolve_config(args)
    if not resume:
        info = create_run_dir(run_dir, cfg.yaml_text(), cfg.task, cfg.config_hash())
    else:
        info, _ = open_run_dir(run_dir)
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
    print(f"coteach: {'interrupted' if result.interrupted else 'done'} after {result.steps_done} steps "
          f"in {result.wall_s:.1f} s; metrics {run_dir / 'metrics.jsonl'}", flush=True)
    for r in result.final:
        print(f"  peer {r['peer']}: loss {r['loss']:.4f}", flush=True)
    if result.checkpoint is not None:
        print(f"  checkpoint: {result.checkpoint}", flush=True)
    if result.interrupted:
        print(f"  resume with: coteach launch --resume {run_dir}", flush=True)
        return 130
    return 0
