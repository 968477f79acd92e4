"""Ship both networks of an adaptation run as named flow weights (coteach/tasks/flow/weights/NAME).

    python tools/ship_pair.py RUN --curve benchmarks/results/adapt_curve_kitti.json --name kitti \
        --command "coteach launch --config configs/kitti_adapt.yaml --run-dir runs/kitti_adapt" \
        [--figures benchmarks/results/weights_kitti.json]

Each network is taken from the checkpoint where its no-ground-truth report on the run's held-back frames
is best (the figure ``coteach adapt`` selects by: the highest forward-backward consistent share), read
from ``--curve`` (benchmarks/adapt_curve.py's JSON) or RUN/adapt.json: nothing reads the ground truth
of an evaluation set. ``--figures`` (benchmarks/accuracy.py --shipped's JSON, scored after a first
shipping) records what the weights were measured to reach, for ``coteach weights``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coteach.runtime.checkpoint import Manifest, step_dir
from coteach.tasks.default_weights import save_networks
from coteach.tasks.flow.adapt import SELECT_BY, SELECT_HIGHER
from coteach.tasks.flow.default_model import WEIGHTS_ROOT


def picks(curve: dict, peers: list[int]) -> dict[int, dict]:
    """peer -> its row with the best ``SELECT_BY`` among the run's checkpoints (step 0, the start, excluded)."""
    sign = 1 if SELECT_HIGHER else -1
    out = {}
    for peer in peers:
        rows = [r for r in curve["rows"] if r["peer"] == peer and r["step"] > 0]
        out[peer] = max(rows, key=lambda r: (sign * r[SELECT_BY], r["step"]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--curve", type=Path, required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--command", required=True, help="the command that trained RUN")
    ap.add_argument("--summary", default="", help="one line for `coteach weights`")
    ap.add_argument("--figures", type=Path, help="benchmarks/accuracy.py --shipped JSON with this name's scores")
    args = ap.parse_args(argv)
    curve = json.loads(args.curve.read_text())
    chosen = picks(curve, [0, 1])
    weights = []
    for peer, row in chosen.items():
        folder = step_dir(args.run, row["step"])
        manifest = Manifest.from_json((folder / "manifest.json").read_text(), str(folder / "manifest.json"))
        weights.append((peer, manifest.load_peer(args.run, peer)["model"]))
    recipe = {"command": args.command, "summary": args.summary,
              "selected_by": f"each network's checkpoint with the {'highest' if SELECT_HIGHER else 'lowest'} "
                             f"{SELECT_BY} on the run's held-back frames (coteach adapt's report; no ground truth)",
              "steps": {str(p): r["step"] for p, r in chosen.items()},
              "held_back_report": {str(p): {k: r[k] for k in ("photometric", "fb_consistent", "smoothness")}
                                   for p, r in chosen.items()}}
    if args.figures:
        scored = json.loads(args.figures.read_text())
        mean = scored["weights"][args.name]["mean"]
        recipe["figures"] = {d: {"aepe": round(v["aepe"], 3), **({"fl_all": round(v["fl_all"], 3)}
                                                                   if d.startswith("kitti") else {})}
                             for d, v in mean.items() if d != "synthetic"}   # the dev pairs with ground truth
        recipe["figures_by"] = scored["command"]
    last = step_dir(args.run, max(r["step"] for r in chosen.values()))
    manifest = Manifest.from_json((last / "manifest.json").read_text(), str(last / "manifest.json"))
    target = save_networks(args.run, WEIGHTS_ROOT / args.name, recipe, manifest, weights)
    print(f"shipped {target}: " + ", ".join(f"network {i} = peer {p} step {r['step']}"
                                             for i, (p, r) in enumerate(chosen.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
