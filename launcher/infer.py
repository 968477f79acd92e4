"""``coteach infer``: a trained AMFlow on image pairs, folders of frames or videos.

Inputs (``INPUT...``): two or more image files (consecutive pairs, in the order given), or folders of
frames (natural order, consecutive pairs; nested folders are sequences, see
:class:`coteach.data.frames.FrameFolder`), or video files (consecutive frames, OpenCV). Per pair, in
``--out`` (named after the pair's first frame, ``<sequence>/`` folders kept):

- ``NAME.flo`` (Middlebury) or, with ``--kitti-png``, ``NAME.png`` (KITTI 16-bit: R = u*64 + 2^15,
  G = v*64 + 2^15, B = 1 valid);
- ``NAME_color.png``: the flow in the Middlebury colour coding (coteach/flow/visualize.py);
- with ``--video``, per input, ``SOURCE_flow.mp4``: first frame and coloured flow side by side.

CPU by default (``--device cuda`` for a GPU). The model and its weights come from the checkpoint's run
folder, or without ``--checkpoint`` from the default weights shipped in the package (coteach/flow/trained.py).
``--example`` runs on a sample pair and, as ``--preview`` does, draws the first frame and its coloured flow
in the terminal (what ``make demo`` ends with).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from launcher.errors import UsageError

VIDEO_FPS_DEFAULT = 10.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="CKPT",
                   help="a run folder (its latest checkpoint), a manifest.json, or a peer .pt file next to one "
                        "(default: the default weights shipped with coteach)")
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="two (or more) images, a folder of frames, or a video file")
    p.add_argument("--example", action="store_true",
                   help="instead of INPUT: a sample pair (Middlebury RubberWhale from $COTEACH_DATA or "
                        "../shared/data when present, else a synthetic pair); implies --preview")
    p.add_argument("--preview", action="store_true", help="also draw the first pair and its flow in the terminal")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--peer", type=int, help="which network of the checkpoint (default 0, or the .pt file's)")
    p.add_argument("--kitti-png", action="store_true", help="write KITTI 16-bit flow PNGs instead of .flo")
    p.add_argument("--video", action="store_true", help="also write an mp4 per input: frame | coloured flow")
    p.add_argument("--max-flow", type=float, metavar="PX",
                   help="flow magnitude drawn fully saturated (default: each image's largest)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the network runs (default cpu)")


@dataclass
class Source:
    """One input: a name, how many pairs, and the pairs themselves (name, img1, img2 uint8 RGB)."""

    name: str
    count: int
    pairs: Callable[[], Iterable]
    fps: float = VIDEO_FPS_DEFAULT


def _image_pairs(paths: list[Path]) -> Iterator:
    from coteach.data.base import FlowSample
    from coteach.data.formats import read_image

    prev = read_image(paths[0])
    for a, b in zip(paths, paths[1:]):
        cur = read_image(b)
        yield FlowSample(a.stem, prev, cur)
        prev = cur


def collect_sources(inputs: list[str]) -> list[Source]:
    """The inputs as :class:`Source` s; one clear error for a missing or unusable one."""
    from coteach.data.base import IMAGE_EXTENSIONS

    paths = [Path(p) for p in inputs]
    for p in paths:
        if not p.exists():
            raise UsageError(f"{p}: input not found (give two images, a folder of frames or a video file)")
    images = [p for p in paths if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    if images:
        if len(images) != len(paths):
            raise UsageError("give either image files (consecutive pairs) or folders/videos, not both")
        if len(images) < 2:
            raise UsageError(f"{images[0]}: one image; a pair needs two (or give a folder of frames or a video)")
        return [Source("pairs", len(images) - 1, lambda: _image_pairs(images))]
    sources = []
    for p in paths:
        if p.is_dir():
            from coteach.data.frames import FrameFolder

            frames = FrameFolder(p)
            sources.append(Source(p.resolve().name or "frames", len(frames), lambda f=frames: iter(f)))
        else:
            import cv2

            from coteach.data.frames import VideoFile

            video = VideoFile(p)
            cap = cv2.VideoCapture(str(p))
            fps = cap.get(cv2.CAP_PROP_FPS) or VIDEO_FPS_DEFAULT
            cap.release()
            sources.append(Source(p.stem, len(video), lambda v=video: iter(v),
                                  fps if 0 < fps < 1000 else VIDEO_FPS_DEFAULT))
    return sources


class _VideoOut:
    def __init__(self, path: Path, fps: float):
        self.path, self.fps, self.writer = path, fps, None

    def write(self, frame_rgb: np.ndarray, color_rgb: np.ndarray) -> None:
        import cv2

        side = np.concatenate([frame_rgb, color_rgb], axis=1)
        if self.writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = side.shape[:2]
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self.writer.isOpened():
                raise UsageError(f"{self.path}: OpenCV cannot write an mp4 here (no mp4v encoder?)")
        self.writer.write(cv2.cvtColor(side, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def example_inputs(out: Path) -> tuple[list[str], str]:
    """A sample pair: Middlebury RubberWhale when the data folder has it, else a synthetic pair written to ``out``."""
    from coteach.data.paths import data_root

    folder = data_root() / "middlebury" / "other-data" / "RubberWhale"
    pair = [folder / "frame10.png", folder / "frame11.png"]
    if all(p.is_file() for p in pair):
        return [str(p) for p in pair], f"Middlebury RubberWhale ({folder})"
    from coteach.data.formats import write_image
    from coteach.data.synthetic import SyntheticConfig, make_sample

    sample = make_sample(SyntheticConfig(height=192, width=256, layers=2), 0)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "example_frame1.png", out / "example_frame2.png"]
    write_image(paths[0], sample.img1)
    write_image(paths[1], sample.img2)
    return [str(p) for p in paths], f"a synthetic pair ({data_root()} has no Middlebury RubberWhale)"


def terminal_preview(images: list[np.ndarray], columns: int = 40):
    """Images side by side as rich text: two pixel rows per character (upper half block), ``columns`` wide each."""
    import cv2
    from rich.text import Text

    h, w = images[0].shape[:2]
    rows = max(2, round(columns * h / w / 2) * 2)
    small = [cv2.resize(img, (columns, rows), interpolation=cv2.INTER_AREA) for img in images]
    text = Text()
    for y in range(0, rows, 2):
        for k, img in enumerate(small):
            if k:
                text.append("  ")
            for x in range(columns):
                top, bottom = img[y, x], img[y + 1, x]
                text.append("\u2580", style=f"rgb({top[0]},{top[1]},{top[2]}) on rgb({bottom[0]},{bottom[1]},{bottom[2]})")
        text.append("\n")
    return text


def infer(args: argparse.Namespace) -> int:
    import torch
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    from coteach.data.base import DatasetError
    from coteach.data.formats import write_flo, write_image, write_kitti_flow
    from coteach.flow.inference import predict_flow
    from coteach.flow.peer import images_to_tensor
    from coteach.flow.trained import load_trained
    from coteach.flow.visualize import flow_to_color

    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available to this torch build; use --device cpu")
    if args.max_flow is not None and args.max_flow <= 0:
        raise UsageError(f"--max-flow {args.max_flow}: must be > 0 pixels")
    if args.example:
        if args.inputs:
            raise UsageError("--example runs on a sample pair: drop the INPUT arguments")
        args.inputs, about = example_inputs(Path(args.out))
        args.preview = True
        print(f"coteach: example pair: {about}", flush=True)
    elif not args.inputs:
        raise UsageError("give INPUT (two images, a folder of frames or a video file), or --example")
    sources = collect_sources(args.inputs)           # input errors before the model is loaded
    trained = load_trained(args.checkpoint, args.peer, args.device)
    device = torch.device(args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = sum(s.count for s in sources)
    ext = ".png" if args.kitti_png else ".flo"
    stderr = Console(stderr=True)
    videos: list[Path] = []
    written = 0
    first: list[np.ndarray] = []
    columns = (TextColumn("[bold]infer"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.description}"))
    with Progress(*columns, console=stderr, disable=not stderr.is_terminal) as progress:
        task = progress.add_task("", total=total)
        for source in sources:
            video = _VideoOut(out / f"{source.name}_flow.mp4", source.fps) if args.video else None
            try:
                for sample in source.pairs():
                    if sample.img1.shape != sample.img2.shape:
                        raise DatasetError(f"pair {sample.name}: the frames differ in size "
                                           f"({sample.img1.shape[1]}x{sample.img1.shape[0]} and "
                                           f"{sample.img2.shape[1]}x{sample.img2.shape[0]})")
                    progress.update(task, description=sample.name)
                    img1 = images_to_tensor(sample.img1[None], device)
                    img2 = images_to_tensor(sample.img2[None], device)
                    flow = predict_flow(trained.model, img1, img2)[0].permute(1, 2, 0).cpu().numpy()
                    base = out / sample.name
                    base.parent.mkdir(parents=True, exist_ok=True)
                    if args.kitti_png:
                        write_kitti_flow(base.with_name(base.name + ext), flow)
                    else:
                        write_flo(base.with_name(base.name + ext), flow)
                    color = flow_to_color(flow, args.max_flow)
                    write_image(base.with_name(base.name + "_color.png"), color)
                    if video is not None:
                        video.write(sample.img1, color)
                    if not first:
                        first = [sample.img1, color]
                        first_name = base.with_name(base.name + "_color.png")
                    written += 1
                    progress.advance(task)
            finally:
                if video is not None:
                    video.close()
                    if video.writer is not None:
                        videos.append(video.path)
    kind = "KITTI PNG" if args.kitti_png else ".flo"
    print(f"coteach: {written} flows ({kind} + _color.png) in {out} from {trained.describe()}", flush=True)
    for v in videos:
        print(f"  video: {v}", flush=True)
    if args.preview and first:
        console = Console()
        if console.is_terminal:
            console.print(terminal_preview(first))
            print(f"  left: the first frame; right: its flow ({first_name}; colour = direction, "
                  f"saturation = speed)", flush=True)
        else:
            print(f"  the flow of the first pair: {first_name} (colour = direction, saturation = speed; "
                  f"drawn here when run in a terminal)", flush=True)
    return 0
