"""``coteach worker``: one peer process (started by ``coteach launch`` or by hand on another host)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from coteach.runtime.peer_process import PeerOptions, run_peer
from coteach.runtime.run_config import RunConfig
from coteach.runtime.task import Task


def build_from_config_text(text: str) -> tuple[Task, RunConfig]:
    """The task and run config of a WELCOME's config text (validated like a config file)."""
    import yaml

    from coteach.config import config_from_mapping

    cfg = config_from_mapping(yaml.safe_load(text))
    return cfg.entry.build(cfg.task_config, cfg.run), cfg.run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, help="coordinator address, e.g. tcp://HEAD:5555")
    p.add_argument("--rank", type=int, help="requested rank (ignored with CURVE: the key decides)")
    p.add_argument("--run-dir", default="coteach-worker", help="where this peer writes its checkpoints")
    p.add_argument("--task", default="flow", help="task name (must match the coordinator's)")
    p.add_argument("--keys", help="CURVE: folder from `coteach keys generate` (this worker's key pair "
                                   "and the coordinator's public key)")
    p.add_argument("--join-timeout", type=float, default=120.0)
    p.add_argument("--heartbeat-ivl", type=float, default=1.0)
    p.add_argument("--heartbeat-timeout", type=float, default=5.0)


def worker(args: argparse.Namespace) -> int:
    curve = None
    if args.keys:
        from coteach.runtime.security import load_client_keys

        curve = load_client_keys(args.keys, args.rank)
    # the tasks' modules (torch, OpenCV, ...) are imported before joining: imported after WELCOME they
    # hold the interpreter for seconds under load, and the heartbeat thread with it
    import coteach.config  # noqa: F401

    opts = PeerOptions(connect=args.connect, run_dir=Path(args.run_dir), task_name=args.task,
                       rank_hint=args.rank, curve=curve, join_timeout_s=args.join_timeout,
                       heartbeat_ivl_s=args.heartbeat_ivl, heartbeat_timeout_s=args.heartbeat_timeout)
    return run_peer(opts, build_from_config_text)


def main() -> None:
    from coteach.runtime.config import ConfigError

    parser = argparse.ArgumentParser(prog="coteach worker", description=__doc__)
    add_arguments(parser)
    try:
        sys.exit(worker(parser.parse_args()))
    except ConfigError as exc:  # e.g. a missing key file: one line, as from `coteach worker`
        print(f"coteach worker: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
