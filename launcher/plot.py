"""``coteach plot RUN_DIR``: PNG plots of a run's ``metrics.jsonl`` (matplotlib, Agg backend).

Written to ``--out`` (default ``RUN_DIR/plots``), each with one line per peer over steps:

- ``losses.png``: the loss and its parts loss_ph, loss_sm, loss_ss;
- ``schedule.png``: R(T), lambda2 and the learning rate (the same for every peer);
- ``occlusion.png``: the share of occluded pixels and the share filtered by R(T);
- ``disagreement.png``: the disagreement of each peer with its teacher.

A plot whose keys the run's task does not log (the toy task has no loss parts) is left out.
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from coteach.runtime.metrics import MetricsError, read_metrics
from coteach.runtime.run_dir import RunDirError
from launcher.errors import UsageError

PLOTS = (
    ("losses", "loss", [("loss", "loss"), ("loss_ph", "photometric (loss_ph)"), ("loss_sm", "smoothness (loss_sm)"),
                        ("loss_ss", "self-supervision (loss_ss)")]),
    ("schedule", "schedule", [("R", "R(T), filter threshold"), ("lambda2", "lambda2"), ("lr", "learning rate")]),
    ("occlusion", "occlusion", [("occluded", "share occluded"), ("filtered", "share filtered by R(T)")]),
    ("disagreement", "disagreement", [("disagreement", "disagreement with the teacher")]),
)
PER_RUN = {"R", "lambda2", "lr"}  # schedule values: the same for every peer, one line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (with metrics.jsonl)")
    p.add_argument("--out", metavar="DIR", help="where to write the PNGs (default RUN_DIR/plots)")


def read_records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: run folder not found")
    if not path.is_file():
        raise RunDirError(f"{run_dir}: no metrics.jsonl (not a coteach run folder, or no step finished yet)")
    try:  # the runtime's reader: a torn last line (a run cut short) is left out, damage elsewhere named
        every = read_metrics(path)
    except MetricsError as exc:
        raise UsageError(f"{exc} (file damaged?)") from None
    records = [rec for rec in every if isinstance(rec.get("step"), int) and isinstance(rec.get("peer"), int)]
    if not records:
        raise UsageError(f"{path}: no step records yet; nothing to plot")
    return records


def series(records: list[dict], key: str) -> dict[int, tuple[list[int], list[float]]]:
    """peer -> (steps, values) of ``key`` (numbers only; nulls are gaps)."""
    out: dict[int, tuple[list[int], list[float]]] = defaultdict(lambda: ([], []))
    for r in records:
        v = r.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            steps, values = out[r["peer"]]
            steps.append(r["step"] + 1)
            values.append(float(v))
    return dict(out)


def plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(args.run_dir)
    records = read_records(run_dir)
    out = Path(args.out) if args.out else run_dir / "plots"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, title, keys in PLOTS:
        present = [(k, label, series(records, k)) for k, label in keys]
        present = [(k, label, s) for k, label, s in present if s]
        if not present:
            continue
        fig, axes = plt.subplots(len(present), 1, figsize=(8, 2.6 * len(present)), sharex=True, squeeze=False)
        for ax, (key, label, by_peer) in zip(axes[:, 0], present):
            peers = sorted(by_peer)[:1] if key in PER_RUN else sorted(by_peer)
            for peer in peers:
                steps, values = by_peer[peer]
                ax.plot(steps, values, label=None if key in PER_RUN else f"peer {peer}", linewidth=1.2,
                        drawstyle="steps-post" if key in PER_RUN else "default")
            ax.set_ylabel(key)
            ax.set_title(label, fontsize=10)
            low = min(min(v) for _, v in by_peer.values())
            if key == "lr" and low > 0 and max(max(v) for _, v in by_peer.values()) > 20 * low:
                ax.set_yscale("log")
            if key not in PER_RUN and len(peers) > 1:
                ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("step")
        fig.suptitle(f"{title} - {run_dir.name}", fontsize=11)
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    print(f"coteach: {len(written)} plots in {out}: " + ", ".join(p.name for p in written), flush=True)
    return 0
