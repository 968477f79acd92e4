"""``coteach export``: a checkpoint's network as TorchScript or ONNX, through its task's tools.

``--task`` (default flow) picks the task (coteach/tasks/tools.py). The graph takes two images
``[B, 3, H, W]`` (floats in [0, 1], padded to the model's multiple) and returns the task's full-resolution
map of the first (flow: the forward flow ``[B, 2, H, W]``; stereo: the left disparity ``[B, 1, H, W]``,
docs/stereo.md); it is traced for one input size (``--size``, default the run's training size rounded up
to the multiple, and ``--batch``).
"""
from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from launcher.errors import UsageError
from launcher.tools import add_task_argument, add_weights_argument, task_name, task_tools


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_task_argument(p)
    p.add_argument("--checkpoint", metavar="CKPT",
                   help="a run folder (its latest checkpoint), a manifest.json, or a peer .pt file next to one "
                        "(default: the task's default weights, where coteach ships them)")
    p.add_argument("--format", required=True, choices=["torchscript", "onnx"], help="what to write")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write (e.g. flow.pt, flow.onnx)")
    p.add_argument("--peer", type=int, help="which network of the checkpoint (default 0, or the .pt file's)")
    add_weights_argument(p)
    p.add_argument("--size", metavar="HxW", help="input height x width, multiples of the model's multiple "
                                                 "(default: the run's training size, rounded up)")
    p.add_argument("--batch", type=int, default=1, help="input batch size (default 1)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 16; default 17)")


def _size(text: str | None, default: tuple[int, int], multiple: int) -> tuple[int, int]:
    if text is None:
        h, w = default
        return -(-h // multiple) * multiple, -(-w // multiple) * multiple
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size {text!r}: expected HEIGHTxWIDTH, e.g. --size 256x832") from None
    if h <= 0 or w <= 0 or h % multiple or w % multiple:
        raise UsageError(f"--size {text}: height and width must be positive multiples of {multiple} "
                         f"(this model's padding multiple; pad the frames to it)")
    return h, w


def export(args: argparse.Namespace) -> int:
    tools = task_tools(task_name(args))
    if args.format == "onnx":
        if importlib.util.find_spec("onnx") is None:
            raise UsageError("--format onnx needs the onnx package: install it with `.venv/bin/pip install onnx` "
                             "(or `pip install onnx`)")
        if args.opset < tools.min_onnx_opset:
            raise UsageError(f"--opset {args.opset}: ONNX export needs opset >= {tools.min_onnx_opset} (GridSample)")
    if args.batch < 1:
        raise UsageError(f"--batch {args.batch}: must be >= 1")
    network = tools.load(args.checkpoint, args.peer, "cpu", args.weights)
    h, w = _size(args.size, network.data_size, network.multiple)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    signature = tools.export(network, args.format, out, args.batch, h, w, args.opset)
    print(f"coteach: {args.format} of {network.label} in {out}: {signature}", flush=True)
    return 0
