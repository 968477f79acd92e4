"""The one place where tasks register: name -> (config dataclass, task constructor)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from coteach.flow.task import FlowConfig, FlowTask
from coteach.runtime.run_config import RunConfig
from coteach.runtime.task import Task
from coteach.toy.task import ToyConfig, ToyTask


@dataclass(frozen=True)
class TaskEntry:
    name: str
    config_cls: type
    build: Callable[[Any, RunConfig], Task]


TASKS: dict[str, TaskEntry] = {
    "flow": TaskEntry("flow", FlowConfig, FlowTask),
    "toy": TaskEntry("toy", ToyConfig, ToyTask),
}
