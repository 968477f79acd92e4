"""Ship one network of a flow run as the default weights (coteach/flow/default_model.py).

    .venv/bin/python benchmarks/ship_default.py RUN [--out coteach/flow/default_weights] [--val-samples 64]
                                                [--every-checkpoint] [--against-default]

Every network of RUN's latest checkpoint (with ``--every-checkpoint``: of every committed checkpoint) is
scored on RUN's own held-out synthetic validation set (never on the real benchmarks it will be reported
on); the one with the lowest AEPE is written to ``--out`` with the run's resolved config and a
recipe.json (the command that trained it, the selection, every score). With ``--against-default`` the
weights shipped now are scored on the same pairs too, and stay unless a network of RUN beats them
(scores of two runs' own validation sets are not comparable: each run draws its pairs from its seed).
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
from coteach.runtime.checkpoint import Manifest, read_latest, step_dir  # noqa: E402
from launcher.evaluate import model_predictor, open_samples  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", help="the run folder")
    p.add_argument("--out", default=str(DEFAULT_DIR))
    p.add_argument("--val-samples", type=int, default=64)
    p.add_argument("--command", help="the command that trained RUN (for recipe.json)")
    p.add_argument("--every-checkpoint", action="store_true",
                   help="choose among the networks of every committed checkpoint, not only the latest")
    p.add_argument("--against-default", action="store_true",
                   help="also score the weights shipped now on the same pairs; keep them unless RUN beats them")
    args = p.parse_args(argv)
    run = Path(args.run)
    cfg = run_config(run)
    _, samples = open_samples("synthetic", cfg.task_config.data, args.val_samples)
    manifests = [read_latest(run)]
    if args.every_checkpoint:
        manifests = [Manifest.from_json(m.read_text(encoding="utf-8"), str(m))
                     for m in sorted(run.glob("checkpoints/step_*/manifest.json"))]
    scores: dict[tuple[int, int], float] = {}
    for manifest in manifests:
        path = step_dir(run, manifest.step) / "manifest.json"
        for peer in range(len(manifest.peers)):
            predict, _ = model_predictor(str(path), peer)
            scores[manifest.step, peer] = float(evaluate(samples, predict)[0]["all/epe"])
            print(f"step {manifest.step} network {peer}: synthetic validation AEPE "
                  f"{scores[manifest.step, peer]:.3f}", flush=True)
    step, best = min(scores, key=scores.__getitem__)
    replaced = None
    if args.against_default:
        shipped = shipped_score(samples)
        print(f"the weights shipped now: synthetic validation AEPE {shipped:.3f} on the same pairs", flush=True)
        if shipped <= scores[step, best]:
            print(f"kept the shipped weights: no network of {run} beats them ({scores[step, best]:.3f} at best)")
            return 0
        replaced = {"sha256": shipped_sha256(), "validation_aepe_on_these_pairs": shipped}
    where = "every committed checkpoint" if args.every_checkpoint else "the latest checkpoint"
    recipe = {"command": args.command or f"coteach launch --config {run / 'config.yaml'}",
              "selected_by": f"lowest AEPE on the run's {args.val_samples} held-out synthetic validation pairs, "
                             f"among the networks of {where}",
              "validation_aepe": [scores[s, p] for s, p in sorted(scores) if s == step],
              "validation_aepe_by_step": {str(s): [scores[s, p] for q, p in sorted(scores) if q == s]
                                          for s in sorted({s for s, _ in scores})},
              "init_from": cfg.run.init_from,
              **({"replaced": replaced} if replaced else {}),
              "shipped_by": shlex.join(["python", "benchmarks/ship_default.py", *(argv or sys.argv[1:])])}
    chosen = next(m for m in manifests if m.step == step)
    out = save_default(run, best, args.out, recipe, chosen)
    print(f"shipped network {best} of {run} step {step} to {out}: {json.dumps(recipe['validation_aepe'])}")
    return 0


def shipped_score(samples: list) -> float:
    """AEPE of the weights shipped in the package now on ``samples``."""
    predict, _ = model_predictor(None, None)
    return float(evaluate(samples, predict)[0]["all/epe"])


def shipped_sha256() -> str | None:
    recipe = DEFAULT_DIR / "recipe.json"
    return json.loads(recipe.read_text(encoding="utf-8")).get("sha256") if recipe.is_file() else None


if __name__ == "__main__":
    sys.exit(main())
