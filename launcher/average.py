"""``coteach average RUN --out RUN_AVG``: a run's networks averaged over a stretch of its checkpoints
(coteach/runtime/averaging.py), written as a run folder that ``init_from``, ``--checkpoint`` and
``coteach average`` read."""
from __future__ import annotations

import argparse

from coteach.runtime.averaging import average_run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN", help="a run folder with committed checkpoints")
    p.add_argument("--out", required=True, metavar="FOLDER", help="the averaged run folder to write (new or empty)")
    p.add_argument("--from-step", type=int, default=0, metavar="N",
                   help="average the checkpoints from step N on (default 0: all of them)")
    p.add_argument("--to-step", type=int, metavar="N", help="... up to step N (default: the last)")


def average(args: argparse.Namespace) -> int:
    record = average_run(args.run, args.out, args.from_step, args.to_step)
    steps = record["steps"]
    print(f"averaged {len(steps)} checkpoints of {args.run} (steps {steps[0]}..{steps[-1]}) for peers "
          f"{', '.join(map(str, record['peers']))}: {args.out}")
    return 0
