"""Ship one network of a flow run as the default weights (coteach/flow/default_model.py).

    .venv/bin/python benchmarks/ship_default.py RUN [--out coteach/flow/default_weights] [--val-samples 64]
                                                [--every-checkpoint] [--average K] [--against-default]

Every network of RUN's latest checkpoint (with ``--every-checkpoint``: of every committed checkpoint) is
scored on RUN's own held-out synthetic validation set (never on the real benchmarks it will be reported
on); the one with the lowest AEPE is written to ``--out`` with the run's resolved config and a
recipe.json (the command that trained it, the selection, every score). ``--average K`` adds one
candidate per network, its weights averaged over the last K committed checkpoints (the steps of a run
this short are noisy; their mean often generalises better than any one of them). With ``--against-default`` the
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
    p.add_argument("--average", type=int, default=0, metavar="K",
                   help="also a candidate per network: its weights averaged over the last K committed checkpoints")
    p.add_argument("--against-default", action="store_true",
                   help="also score the weights shipped now on the same pairs; keep them unless RUN beats them")
    args = p.parse_args(argv)
    run = Path(args.run)
    cfg = run_config(run)
    _, samples = open_samples("synthetic", cfg.task_config.data, args.val_samples)
    committed = [Manifest.from_json(m.read_text(encoding="utf-8"), str(m))
                 for m in sorted(run.glob("checkpoints/step_*/manifest.json"))]
    manifests = committed if args.every_checkpoint else [read_latest(run)]
    if args.average and len(committed) < args.average:
        raise SystemExit(f"--average {args.average}: {run} has only {len(committed)} committed checkpoints")
    scores: dict[tuple[int, int], float] = {}
    for manifest in manifests:
        path = step_dir(run, manifest.step) / "manifest.json"
        for peer in range(len(manifest.peers)):
            predict, _ = model_predictor(str(path), peer)
            scores[manifest.step, peer] = float(evaluate(samples, predict)[0]["all/epe"])
            print(f"step {manifest.step} network {peer}: synthetic validation AEPE "
                  f"{scores[manifest.step, peer]:.3f}", flush=True)
    averaged: dict[int, tuple[float, dict]] = {}  # peer -> (score, averaged weights)
    window = committed[-args.average:] if args.average else []
    for peer in range(len(window[-1].peers) if window else 0):
        weights = average_weights([m.load_peer(run, peer)["model"] for m in window])
        predict, network = model_predictor(str(step_dir(run, window[-1].step) / "manifest.json"), peer)
        network.model.load_state_dict(weights)
        averaged[peer] = (float(evaluate(samples, predict)[0]["all/epe"]), weights)
        print(f"network {peer} averaged over steps {window[0].step}..{window[-1].step}: synthetic validation "
              f"AEPE {averaged[peer][0]:.3f}", flush=True)
    step, best = min(scores, key=scores.__getitem__)
    best_score, weights = scores[step, best], None
    if averaged and min(v[0] for v in averaged.values()) < best_score:
        best = min(averaged, key=lambda q: averaged[q][0])
        step, (best_score, weights) = window[-1].step, averaged[best]
    replaced = None
    if args.against_default:
        shipped = shipped_score(samples)
        print(f"the weights shipped now: synthetic validation AEPE {shipped:.3f} on the same pairs", flush=True)
        if shipped <= best_score:
            print(f"kept the shipped weights: no network of {run} beats them ({best_score:.3f} at best)")
            return 0
        replaced = {"sha256": shipped_sha256(), "validation_aepe_on_these_pairs": shipped}
    where = "every committed checkpoint" if args.every_checkpoint else "the latest checkpoint"
    if args.average:
        where += f", and each network's weights averaged over the last {args.average} checkpoints"
    recipe = {"command": args.command or f"coteach launch --config {run / 'config.yaml'}",
              "selected_by": f"lowest AEPE on the run's {args.val_samples} held-out synthetic validation pairs, "
                             f"among the networks of {where}",
              "validation_aepe": ([averaged[q][0] for q in sorted(averaged)] if weights is not None
                                  else [scores[s, q] for s, q in sorted(scores) if s == step]),
              "validation_aepe_by_step": {str(s): [scores[s, q] for r, q in sorted(scores) if r == s]
                                          for s in sorted({s for s, _ in scores})},
              **({"averaged_steps": [m.step for m in window],
                  "validation_aepe_averaged": [averaged[q][0] for q in sorted(averaged)]} if averaged else {}),
              **({"weights": f"the mean of network {best}'s weights over steps "
                             f"{window[0].step}..{window[-1].step}"} if weights is not None else {}),
              "init_from": cfg.run.init_from,
              **({"replaced": replaced} if replaced else {}),
              "shipped_by": shlex.join(["python", "benchmarks/ship_default.py", *(argv or sys.argv[1:])])}
    chosen = next(m for m in committed + manifests if m.step == step)
    out = save_default(run, best, args.out, recipe, chosen, weights=weights)
    print(f"shipped network {best} of {run} step {step}{' (averaged)' if weights is not None else ''} to {out}: "
          f"{json.dumps(recipe['validation_aepe'])}")
    return 0


def average_weights(states: list[dict]) -> dict:
    """The element-wise mean of model state dicts of one architecture (floats; other entries: the last's)."""
    last = states[-1]
    return {k: (sum(s[k].double() for s in states) / len(states)).to(v.dtype) if v.is_floating_point() else v
            for k, v in last.items()}


def shipped_score(samples: list) -> float:
    """AEPE of the weights shipped in the package now on ``samples``."""
    predict, _ = model_predictor(None, None)
    return float(evaluate(samples, predict)[0]["all/epe"])


def shipped_sha256() -> str | None:
    recipe = DEFAULT_DIR / "recipe.json"
    return json.loads(recipe.read_text(encoding="utf-8")).get("sha256") if recipe.is_file() else None


if __name__ == "__main__":
    sys.exit(main())
