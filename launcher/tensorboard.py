"""Optional TensorBoard logging (``--tensorboard``): every scalar of every step record, per peer."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from coteach.runtime.events import RunEvent
from coteach.runtime.local import RunObserver
from coteach.runtime.schedule import StepPlan
from launcher.errors import UsageError


def require_tensorboard() -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise UsageError("--tensorboard needs the tensorboard package: .venv/bin/pip install tensorboard") from None


class TensorBoardLog(RunObserver):
    """Writes ``peer<i>/<key>`` scalars (losses, occlusion shares, step time) and the schedule."""

    def __init__(self, log_dir: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise UsageError("--tensorboard needs the tensorboard package: .venv/bin/pip install tensorboard") from None
        self.writer = SummaryWriter(str(log_dir))
        self.log_dir = log_dir

    def on_step(self, plan: StepPlan, records: Sequence[dict]) -> None:
        step = plan.step + 1
        for key in ("R", "lambda2", "lr"):
            self.writer.add_scalar(f"schedule/{key}", getattr(plan, key), step)
        for rec in records:
            for key, value in rec.items():
                if key in ("step", "epoch", "peer", "R", "lambda2", "lr") or not isinstance(value, (int, float)):
                    continue
                self.writer.add_scalar(f"peer{rec['peer']}/{key}", value, step)
        self.writer.flush()

    def on_event(self, event: RunEvent) -> None:
        self.writer.add_text("events", event.text)

    def close(self) -> None:
        self.writer.close()
