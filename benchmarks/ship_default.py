"""Ship one network of a flow run as the default weights (coteach/flow/default_model.py).

    .venv/bin/python benchmarks/ship_default.py RUN [--out coteach/flow/default_weights] [--val-samples 64]

Every network of RUN's latest checkpoint is scored on RUN's own held-out synthetic validation set (never
on the real benchmarks it will be reported on); the one with the lowest AEPE is written to ``--out``
with the run's resolved config and a recipe.json (the command that trained it, the selection, its score).
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coteach.eval.metrics import evaluate  # noqa: E402
from coteach.flow.default_model import DEFAULT_DIR, save_default  # noqa: E402
from coteach.flow.trained import run_config  # noqa: E402
from coteach.runtime.checkpoint import read_latest  # noqa: E402
from launcher.evaluate import model_predictor, open_samples  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", help="the run folder")
    p.add_argument("--out", default=str(DEFAULT_DIR))
    p.add_argument("--val-samples", type=int, default=64)
    p.add_argument("--command", help="the command that trained RUN (for recipe.json)")
    args = p.parse_args(argv)
    run = Path(args.run)
    cfg = run_config(run)
    _, samples = open_samples("synthetic", cfg.task_config.data, args.val_samples)
    scores = []
    for peer in range(len(read_latest(run).peers)):
        predict, _ = model_predictor(str(run), peer)
        scores.append(float(evaluate(samples, predict)[0]["all/epe"]))
        print(f"network {peer}: synthetic validation AEPE {scores[-1]:.3f}", flush=True)
    best = min(range(len(scores)), key=scores.__getitem__)
    recipe = {"command": args.command or f"coteach launch --config {run / 'config.yaml'}",
              "selected_by": f"lowest AEPE on the run's {args.val_samples} held-out synthetic validation pairs",
              "validation_aepe": scores, "init_from": cfg.run.init_from,
              "shipped_by": shlex.join(["python", "benchmarks/ship_default.py", *(argv or sys.argv[1:])])}
    out = save_default(run, best, args.out, recipe)
    print(f"shipped network {best} of {run} to {out}: {json.dumps(recipe['validation_aepe'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
