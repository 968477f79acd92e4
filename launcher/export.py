"""``coteach export``: a checkpoint's AMFlow as TorchScript or ONNX (see coteach/flow/export.py).

The graph takes two images ``[B, 3, H, W]`` (floats in [0, 1], padded to the model's multiple) and
returns the full-resolution forward flow ``[B, 2, H, W]``; it is traced for one input size
(``--size``, default the run's training size rounded up to the multiple, and ``--batch``).
"""
from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from launcher.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="CKPT",
                   help="a run folder (its latest checkpoint), a manifest.json, or a peer .pt file next to one "
                        "(default: the default weights shipped with coteach)")
    p.add_argument("--format", required=True, choices=["torchscript", "onnx"], help="what to write")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write (e.g. flow.pt, flow.onnx)")
    p.add_argument("--peer", type=int, help="which network of the checkpoint (default 0, or the .pt file's)")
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
    from coteach.flow.export import MIN_ONNX_OPSET, export_onnx, export_torchscript
    from coteach.flow.trained import load_trained

    if args.format == "onnx":
        if importlib.util.find_spec("onnx") is None:
            raise UsageError("--format onnx needs the onnx package: install it with `.venv/bin/pip install onnx` "
                             "(or `pip install onnx`)")
        if args.opset < MIN_ONNX_OPSET:
            raise UsageError(f"--opset {args.opset}: ONNX export needs opset >= {MIN_ONNX_OPSET} (GridSample)")
    if args.batch < 1:
        raise UsageError(f"--batch {args.batch}: must be >= 1")
    trained = load_trained(args.checkpoint, args.peer, "cpu")
    h, w = _size(args.size, trained.data_size, trained.model_cfg.multiple)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"run_dir": str(trained.run_dir), "run_id": trained.run_id, "step": trained.step,
            "peer": trained.peer}
    if args.format == "torchscript":
        export_torchscript(trained.model, out, args.batch, h, w, meta)
        how = "torch.jit.load(FILE)(img1, img2)"
    else:
        export_onnx(trained.model, out, args.batch, h, w, opset=args.opset)
        how = "inputs img1, img2, output flow"
    print(f"coteach: {args.format} of {trained.describe()} in {out}: two [{args.batch}, 3, {h}, {w}] images "
          f"(floats in [0, 1], padded to a multiple of {trained.model_cfg.multiple}) -> flow "
          f"[{args.batch}, 2, {h}, {w}] ({how})", flush=True)
    return 0
