"""A whole experiment's configuration: the runtime's sections plus the sections of one task.

A config file is YAML::

    task: flow            # which task (registered in coteach/tasks.py)
    seed: 0
    batch_size: 4
    schedule: {...}       # coteach.runtime.schedule.ScheduleConfig
    runtime: {...}        # coteach.runtime.run_config.RuntimeConfig
    model: {...}          # the task's own sections (for flow: model, loss, data, augment, optim)

:func:`load_config` validates everything at load time and raises ConfigError naming the key.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import yaml

from coteach.runtime.config import ConfigError, apply_overrides, from_mapping, read_yaml, to_mapping
from coteach.runtime.run_config import RunConfig
from coteach.tasks import TASKS, TaskEntry

_RUN_KEYS = {f.name for f in dataclasses.fields(RunConfig)}


@dataclass(frozen=True)
class Config:
    task: str
    run: RunConfig
    task_config: Any

    @property
    def entry(self) -> TaskEntry:
        return TASKS[self.task]

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {"task": self.task}
        out.update(to_mapping(self.run))
        out.update(to_mapping(self.task_config))
        return out

    def yaml_text(self) -> str:
        return yaml.safe_dump(self.to_mapping(), sort_keys=False)

    def config_hash(self) -> str:
        """Hash of what determines the computation (runtime placement and fault drills excluded)."""
        data = self.to_mapping()
        rt = dict(data["runtime"])
        for key in ("kind", "transport", "bind", "telemetry_bind", "faults", "keys_dir", "curve",
                    "max_restarts", "heartbeat_ivl_s", "heartbeat_timeout_s", "join_timeout_s",
                    "step_deadline_factor", "step_deadline_floor_s", "pin_cores", "checkpoint_every"):
            rt.pop(key, None)
        data["runtime"] = rt
        canonical = yaml.safe_dump(data, sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]

    def replace_run(self, **runtime_changes: Any) -> "Config":
        rt = dataclasses.replace(self.run.runtime, **runtime_changes)
        rt.validate()
        return dataclasses.replace(self, run=dataclasses.replace(self.run, runtime=rt))


def config_from_mapping(data: Mapping[str, Any]) -> Config:
    data = dict(data)
    task = data.pop("task", "flow")
    if task not in TASKS:
        raise ConfigError(f"task: {task!r} is not a known task (allowed: {', '.join(sorted(TASKS))})")
    entry = TASKS[task]
    run_part = {k: v for k, v in data.items() if k in _RUN_KEYS}
    task_part = {k: v for k, v in data.items() if k not in _RUN_KEYS}
    task_fields = {f.name for f in dataclasses.fields(entry.config_cls)}
    unknown = [k for k in task_part if k not in task_fields]
    if unknown:
        allowed = sorted(["task", *_RUN_KEYS, *task_fields])
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(allowed)})")
    run = from_mapping(RunConfig, run_part)
    task_config = from_mapping(entry.config_cls, task_part)
    check = getattr(task_config, "check_with_run", None)
    if callable(check):
        check(run)
    return Config(task, run, task_config)


def load_config(path: str | None, overrides: Sequence[str] = ()) -> Config:
    """Read ``path`` (or only defaults when None), apply ``--set`` overrides, validate."""
    data = read_yaml(path) if path else {}
    apply_overrides(data, overrides)
    return config_from_mapping(data)
