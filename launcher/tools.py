"""``--task NAME`` of ``coteach eval``, ``infer`` and ``export``: the task whose tools run the command.

The tools are declared in the task registry (coteach/tasks/__init__.py, ``TaskEntry.tools``) and
typed by coteach/tasks/tools.py; this module only looks them up and turns a missing one, or a method
the task does not have, into a one-line usage error.
"""
from __future__ import annotations

import argparse
from typing import Optional

from coteach.tasks import tools_of, with_tools
from coteach.tasks.tools import Network, Predict, TaskTools
from launcher.errors import UsageError

DEFAULT_TASK = "flow"


def add_task_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default=None, metavar="NAME",
                   help=f"the task whose network or methods run (default {DEFAULT_TASK}; the tasks with tools: "
                        f"{', '.join(with_tools())})")


def task_name(args: argparse.Namespace) -> str:
    return getattr(args, "task", None) or DEFAULT_TASK


def task_tools(task: str) -> TaskTools:
    """The tools of ``task``; a UsageError naming the tasks that have them when it has none."""
    try:
        return tools_of(task)
    except LookupError as exc:
        raise UsageError(f"--task {task}: {exc.args[0]}") from None


def check_method(tools: TaskTools, task: str, method: str) -> None:
    if method not in tools.methods:
        raise UsageError(f"--method {method}: not a method of the {task} task (one of {', '.join(tools.methods)})")


def add_weights_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", metavar="NAME", help="shipped weights to use instead of a checkpoint (default: the "
                                                     "task's general ones; `coteach weights` lists them)")


def predictor(tools: TaskTools, task: str, checkpoint: Optional[str], method: Optional[str], peer: Optional[int],
              device: str = "cpu", weights: Optional[str] = None) -> tuple[Predict, str, Optional[Network]]:
    """(predict, label, network) of ``--method`` (network None) or of ``--checkpoint`` (None: the task's
    shipped weights ``weights``, default its general ones, which a task may not have: its load says so)."""
    if method:
        check_method(tools, task, method)
        if checkpoint or weights:
            raise UsageError(f"give --{'checkpoint' if checkpoint else 'weights'} or --method, not both")
        return tools.baseline(method), method, None
    network = tools.load(checkpoint, peer, device, weights)
    return network.predict, network.label, network
