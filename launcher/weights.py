"""``coteach weights``: the weights a task ships (``--weights NAME``, ``init_from: NAME``), one block each:
its name, how many networks, how it was made and what it was measured to reach (its ``recipe.json``)."""
from __future__ import annotations

import argparse

from coteach.tasks.default_weights import network_files, read_recipe
from launcher.tools import add_task_argument, task_name, task_tools


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_task_argument(p)


def list_weights(args: argparse.Namespace) -> int:
    task = task_name(args)
    shipped = task_tools(task).shipped_weights
    for index, (name, folder) in enumerate(shipped.items()):
        recipe = read_recipe(folder)
        n = len(network_files(folder, recipe))
        print(f"{name}{'  (default)' if index == 0 else ''}: {n} network{'s' if n != 1 else ''}, "
              f"{folder}")
        if recipe.get("summary"):
            print(f"  {recipe['summary']}")
        print(f"  made by: {recipe.get('command', '(not recorded)')}")
        for dataset, figures in (recipe.get("figures") or {}).items():
            shown = ", ".join(f"{k} {v:.3g}" if isinstance(v, (int, float)) else f"{k} {v}" for k, v in figures.items())
            print(f"  {dataset}: {shown}")
    return 0
