"""``coteach eval``: score a checkpoint (or an OpenCV baseline, through the same code) on a dataset.

    coteach eval --checkpoint RUN_OR_MANIFEST --dataset middlebury:../shared/data/middlebury [--json OUT]
    coteach eval --dataset middlebury           # the default weights shipped with coteach
    coteach eval --method dis --dataset sintel-clean:../shared/data/sintel
    coteach eval --config configs/middlebury_eval.yaml [--checkpoint RUN]   # several datasets and methods

KIND is one of synthetic, middlebury, sintel-clean, sintel-final, kitti2012, kitti2015, chairs; ROOT
defaults to the kind's folder under ``$COTEACH_DATA`` (or ``../shared/data``). ``synthetic`` scores the
fixed held-out synthetic pairs (of the checkpoint's data config, or the defaults). Middlebury is read in
grey, as the published reference figures are. Metrics: coteach/eval/metrics.py (mean over pairs).
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from launcher.errors import UsageError

KINDS = ("synthetic", "middlebury", "sintel-clean", "sintel-final", "kitti2012", "kitti2015", "chairs")
METHODS = {"dis": "dis_medium", "dis-fast": "dis_fast", "farneback": "farneback", "zero": "zero"}
ROW_KEYS = ("all/epe", "all/fl", "all/1px", "all/3px", "all/5px", "noc/epe", "occ/epe")


@dataclass(frozen=True)
class EvalConfig:
    """An evaluation recipe (``coteach eval --config FILE``): what to score on which datasets."""

    datasets: tuple[str, ...] = ("middlebury",)      # KIND[:ROOT] each
    checkpoint: Optional[str] = None                  # None: the default weights; "none": baselines only
    peer: Optional[int] = None
    methods: tuple[str, ...] = ()                     # OpenCV baselines scored alongside (keys of METHODS)
    samples: int = 16                                 # synthetic: held-out pairs
    json: Optional[str] = None

    def validate(self) -> None:
        from coteach.runtime.config import ConfigError

        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ConfigError(f"methods: unknown {bad} (allowed: {', '.join(sorted(METHODS))})")
        kinds = [d.partition(":")[0] for d in self.datasets]
        if not self.datasets or any(k not in KINDS for k in kinds):
            raise ConfigError(f"datasets: expected KIND[:ROOT] items with KIND one of {', '.join(KINDS)}, "
                              f"got {list(self.datasets)}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="run folder, manifest.json or peer .pt of a flow run "
                                          "(default: the default weights shipped with coteach)")
    src.add_argument("--method", choices=sorted(METHODS), help="an OpenCV baseline instead of a checkpoint")
    p.add_argument("--dataset", metavar="KIND[:ROOT]", help=f"KIND one of {', '.join(KINDS)}")
    p.add_argument("--config", help="an evaluation recipe (e.g. configs/middlebury_eval.yaml) instead of --dataset")
    p.add_argument("--peer", type=int, help="which peer of the checkpoint (default 0)")
    p.add_argument("--samples", type=int, default=16, help="synthetic: how many held-out pairs")
    p.add_argument("--json", dest="json_out", help="also write the results as JSON here")


def open_samples(spec: str, data_cfg=None, count: int = 16) -> tuple[str, list]:
    """The labelled samples of ``KIND[:ROOT]`` (a DatasetError names a missing or wrong folder)."""
    from coteach.data import readers

    kind, _, root = spec.partition(":")
    if kind not in KINDS:
        raise UsageError(f"--dataset {spec!r}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    if kind == "synthetic":
        from coteach.flow.dataset import DataConfig, validation_samples

        return kind, [_synthetic_sample(i, s) for i, s in
                      enumerate(validation_samples(data_cfg or DataConfig(), count))]
    base = Path(root) if root else None
    if kind == "middlebury":
        ds = readers.Middlebury(base or readers.data_root() / "middlebury", color="gray")
    elif kind.startswith("sintel"):
        ds = readers.Sintel(base or readers.data_root() / "sintel", pass_name=kind.split("-")[1])
    elif kind == "kitti2012":
        ds = readers.KITTI2012(base or readers.data_root() / "kitti2012")
    elif kind == "kitti2015":
        ds = readers.KITTI2015(base or readers.data_root() / "kitti2015")
    else:
        ds = readers.FlyingChairs(base or readers.data_root() / "flyingchairs")
    return kind, list(ds)


def _synthetic_sample(i: int, s):
    from coteach.data.base import FlowSample

    return FlowSample(f"synthetic_{i:03d}", s.img1, s.img2, s.flow, None, s.occlusion)


def model_predictor(checkpoint: str | None, peer: int | None) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], object]:
    import torch

    from coteach.flow.inference import predict_flow
    from coteach.flow.peer import images_to_tensor
    from coteach.flow.trained import load_trained

    trained = load_trained(checkpoint, peer)

    def predict(img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = images_to_tensor(img1[None], torch.device("cpu"))
            b = images_to_tensor(img2[None], torch.device("cpu"))
            return predict_flow(trained.model, a, b)[0].permute(1, 2, 0).numpy()

    return predict, trained


def _clean(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def score(predict, method: str, spec: str, samples: list) -> dict:
    """Metrics of ``predict`` on ``samples`` (of dataset ``spec``) as the JSON-ready result of one row."""
    from coteach.eval.metrics import evaluate as run_metrics

    if not any(s.flow is not None for s in samples):
        raise UsageError(f"--dataset {spec}: no samples with ground truth flow to score")
    summary, acc = run_metrics(samples, predict)
    rows = [{"name": n, **{k.replace("all/", "").replace("/", "_"): _clean(m.get(k)) for k in ROW_KEYS}}
            for n, m in zip(acc.names, acc.sample_metrics())]
    for row in rows:
        row["aepe"] = row.pop("epe")
        row["fl_all"] = row.pop("fl")
    return {"dataset": spec.partition(":")[0], "root": spec.partition(":")[2] or None, "method": method,
            "aepe": _clean(summary.get("all/epe")), "fl_all": _clean(summary.get("all/fl")),
            "metrics": {k: _clean(v) for k, v in summary.items()}, "samples": rows}


def print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{result['dataset']}: {result['method']}")
    cols = ["name", "aepe", "fl_all", "1px", "3px", "5px", "noc_epe", "occ_epe"]
    for c in cols:
        table.add_column(c, justify="left" if c == "name" else "right")
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for row in result["samples"]:
        table.add_row(row["name"], *(fmt(row[c]) for c in cols[1:]))
    m = result["metrics"]
    table.add_row("[b]mean[/b]", fmt(result["aepe"]), fmt(result["fl_all"]),
                  *(fmt(m.get(f"all/{k}")) for k in ("1px", "3px", "5px")), fmt(m.get("noc/epe")), fmt(m.get("occ/epe")))
    Console().print(table)


def _write_json(path: str | None, data) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2), encoding="utf-8")
        print(f"coteach: results in {path}")


def _model_source(checkpoint: str | None, peer: int | None):
    """(predict, label, data config of the run) of a checkpoint, or of the default weights for None."""
    from coteach.flow.trained import run_config

    predict, trained = model_predictor(checkpoint, peer)
    return predict, f"checkpoint {trained.describe()}", run_config(trained.run_dir).task_config.data


def evaluate_recipe(args: argparse.Namespace) -> int:
    from coteach.eval.baselines import baseline
    from coteach.runtime.config import from_mapping, read_yaml

    if args.dataset or args.method:
        raise UsageError("--config: the recipe lists the datasets and methods; drop --dataset/--method")
    cfg = from_mapping(EvalConfig, read_yaml(args.config))
    sources = []
    checkpoint = args.checkpoint or cfg.checkpoint
    if checkpoint != "none":
        sources.append(_model_source(checkpoint, args.peer if args.peer is not None else cfg.peer))
    data_cfg = sources[0][2] if sources else None
    sources += [(baseline(METHODS[m]), m, None) for m in cfg.methods]
    results = []
    for spec in cfg.datasets:
        _, samples = open_samples(spec, data_cfg, cfg.samples)
        for predict, label, _ in sources:
            results.append(score(predict, label, spec, samples))
            print_table(results[-1])
    _write_json(args.json_out or cfg.json, {"config": args.config, "results": results})
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from coteach.eval.baselines import baseline

    if args.config:
        return evaluate_recipe(args)
    if not args.dataset:
        raise UsageError("eval: give --dataset KIND[:ROOT] (or --config RECIPE)")
    data_cfg = None
    if not args.method:
        predict, method, data_cfg = _model_source(args.checkpoint, args.peer)
    else:
        predict, method = baseline(METHODS[args.method]), args.method
    kind, samples = open_samples(args.dataset, data_cfg, args.samples)
    result = score(predict, method, args.dataset, samples)
    print_table(result)
    _write_json(args.json_out, result)
    return 0
