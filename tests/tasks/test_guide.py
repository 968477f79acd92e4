"""docs/tasks.md, the guide to writing a task, runs: its runnable blocks define a new task, register it
and train it in both runtimes with equal traces; its quotes of the toy task are the toy task's code;
every name and file path it mentions exists.

The new task is registered for this module's tests only (``coteach.tasks.TASKS`` monkeypatched, nothing
under coteach/ edited), and in the peer processes of the distributed runtime: ``launch_distributed`` (as
``coteach launch`` runs it) starts each peer through a small script that registers the task and then
runs ``coteach worker``'s main, in place of ``python -m launcher.worker``.

Markers in the guide: a fenced ```python block right after

- ``<!-- test: task -->``: part of the new task's module (all of them, in order, make the module);
- ``<!-- test: entry -->``: its registry line, ``"NAME": TaskEntry(NAME, MODULE, CONFIG, TASK),``;
- ``<!-- test: check -->``: run in order in one namespace once the task is registered; every
  ``test_*`` function they define is one of :data:`CHECKLIST` and is called with a ``tmp_path``;
- ``<!-- excerpt: PATH -->``: a quote of PATH, verbatim; a line ``...`` elides lines between two parts.

The guide's code is compiled with the guide's own file name and line numbers, so a failure points at
the line of docs/tasks.md.
"""
from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "tasks.md"
#: The module the guide's task blocks are written to (in a temporary folder put on sys.path)
MODULE = "guide_classify_task"
#: The names the guide proposes for the reader's own files: they must not exist (everything else must)
PROPOSED = {"coteach.classify", "coteach.classify.task", "coteach/classify/task.py", "tests/classify/test_task.py"}
#: The tests of section 6 that a new task should have, as the guide's check blocks define them
CHECKLIST = ("test_distributed_equals_local", "test_resume_is_exact", "test_arrays_match_the_specs",
             "test_the_task_stays_inside_its_boundary")

_MARKER = re.compile(r"^<!--\s*(test|excerpt):", re.M)
_BLOCK = re.compile(r"^<!--\s*(test|excerpt):\s*(\S+)\s*-->\n```python\n(.*?\n)```\n", re.S | re.M)
_DOTTED = re.compile(r"(?<![\w.])((?:coteach|launcher|tests)(?:\.[A-Za-z_]\w*)+)")
_PATH = re.compile(r"(?<![\w./-])((?:coteach|tests|docs|launcher|configs|benchmarks|cluster|docker)/[\w./-]*"
                   r"|README\.md|BENCHMARKS\.md|Makefile|pyproject\.toml)")
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_SPAN = re.compile(r"`([A-Z]\w*)\.([A-Za-z_]\w*)")


class Block:
    def __init__(self, kind: str, arg: str, code: str, line: int):
        self.kind, self.arg, self.code, self.line = kind, arg, code, line  # line: the code's first line

    def padded(self) -> str:
        """The code at its own line numbers of the guide (blank lines before it)."""
        return "\n" * (self.line - 1) + self.code


def guide_blocks() -> list[Block]:
    text = GUIDE.read_text(encoding="utf-8")
    blocks = [Block(m.group(1), m.group(2), m.group(3), text.count("\n", 0, m.start(3)) + 1)
              for m in _BLOCK.finditer(text)]
    # a marker that is not followed by a python block would be skipped silently: refuse it
    assert len(blocks) == len(_MARKER.findall(text)), "a <!-- test/excerpt: --> marker not right before a ```python block"
    assert {b.arg for b in blocks if b.kind == "test"} == {"task", "entry", "check"}
    return blocks


def _of(kind: str, arg: str | None = None) -> list[Block]:
    return [b for b in guide_blocks() if b.kind == kind and (arg is None or b.arg == arg)]


def module_source() -> str:
    """The guide's task blocks as one module, every line at its line number in the guide."""
    lines = [""] * GUIDE.read_text(encoding="utf-8").count("\n")
    for b in _of("test", "task"):
        for i, line in enumerate(b.code.splitlines()):
            lines[b.line - 1 + i] = line
    return "\n".join(lines) + "\n"


def registry_entry() -> tuple[str, str, str, str]:
    """(name, module, config class, task class) of the guide's registry line."""
    (block,) = _of("test", "entry")
    tree = ast.parse("{" + block.code + "}", mode="eval").body
    assert isinstance(tree, ast.Dict) and len(tree.keys) == 1
    key, call = ast.literal_eval(tree.keys[0]), tree.values[0]
    assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "TaskEntry"
    args = tuple(ast.literal_eval(a) for a in call.args)
    assert len(args) == 4 and args[0] == key, args
    return args


def _worker_bootstrap(folder: Path, entry: tuple[str, str, str, str]) -> Path:
    """A peer process's entry point: the guide's task registered, then `coteach worker` as usual."""
    name, _, config_name, task_name = entry
    script = folder / "guide_worker.py"
    script.write_text(
        "import sys\n"
        f"sys.path[:0] = [{str(ROOT)!r}, {str(folder)!r}]\n"
        "from coteach.tasks import TASKS, TaskEntry\n"
        f"TASKS[{name!r}] = TaskEntry({name!r}, {MODULE!r}, {config_name!r}, {task_name!r})\n"
        "from launcher.worker import main\n"
        "main()\n", encoding="utf-8")
    return script


@pytest.fixture(scope="module")
def guide(tmp_path_factory):
    """The guide's task module written out and imported, registered in this process's registry and in
    the peer processes the distributed runtime starts; then the check blocks run. Yields their namespace."""
    import launcher.distributed
    from coteach.tasks import TASKS, TaskEntry

    entry = registry_entry()
    name, module_in_guide, config_name, task_name = entry
    assert module_in_guide in PROPOSED
    folder = tmp_path_factory.mktemp("guide_task")
    (folder / f"{MODULE}.py").write_text(module_source(), encoding="utf-8")
    script = _worker_bootstrap(folder, entry)
    real_command = launcher.distributed.worker_command

    def worker_command(*args, **kwargs):
        cmd = real_command(*args, **kwargs)
        assert cmd[1:3] == ["-m", "launcher.worker"], cmd  # what the bootstrap stands in for
        return [cmd[0], str(script), *cmd[3:]]

    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(folder))
        mp.setitem(TASKS, name, TaskEntry(name, MODULE, config_name, task_name))
        mp.setattr(launcher.distributed, "worker_command", worker_command)
        try:
            module = importlib.import_module(MODULE)
            assert getattr(module, task_name).name == name, "the task's name must be its registry key"
            ns: dict = {"__name__": "guide_checks"}
            checks = _of("test", "check")
            assert checks
            for block in checks:
                exec(compile(block.padded(), str(GUIDE), "exec"), ns)  # noqa: S102 - the guide's own code
            yield ns
        finally:
            sys.modules.pop(MODULE, None)


def test_the_guide_defines_the_checklist_tests(guide):
    defined = [k for k, v in guide.items()
               if k.startswith("test_") and inspect.isfunction(v) and v.__module__ == "guide_checks"]
    assert sorted(defined) == sorted(CHECKLIST)


@pytest.mark.parametrize("name", CHECKLIST)
def test_the_guides_checklist_passes_for_its_task(guide, name, tmp_path):
    fn = guide[name]
    fn(**({"tmp_path": tmp_path} if "tmp_path" in inspect.signature(fn).parameters else {}))


def test_the_toy_excerpts_are_the_toy_tasks_code_verbatim():
    excerpts = _of("excerpt")
    assert len(excerpts) >= 4 and {b.arg for b in excerpts} == {"coteach/tasks/toy/task.py"}
    for b in excerpts:
        lines = (ROOT / b.arg).read_text(encoding="utf-8").splitlines()
        parts: list[list[str]] = [[]]
        for line in b.code.splitlines():
            if line.strip() == "...":
                parts.append([])
            else:
                parts[-1].append(line)
        at = 0
        for part in parts:
            assert part, f"docs/tasks.md line {b.line}: an empty part in an excerpt"
            found = next((i for i in range(at, len(lines) - len(part) + 1) if lines[i:i + len(part)] == part), None)
            assert found is not None, f"docs/tasks.md line {b.line}: not in {b.arg} (in this order):\n" + "\n".join(part)
            at = found + len(part)


def _resolve(dotted: str) -> list:
    """The objects along a dotted name: its longest importable module prefix, then each attribute."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            chain = [importlib.import_module(".".join(parts[:i]))]
        except ModuleNotFoundError as exc:
            if exc.name and not dotted.startswith(exc.name):
                raise  # a missing dependency, not a missing name
            continue
        for attr in parts[i:]:
            chain.append(getattr(chain[-1], attr))
        return chain
    raise ModuleNotFoundError(dotted)


def test_every_dotted_name_in_the_guide_exists():
    text = GUIDE.read_text(encoding="utf-8")
    names = set(_DOTTED.findall(text))
    assert len(names) >= 40, sorted(names)
    missing, classes = [], {}
    for name in sorted(names - PROPOSED):
        try:
            chain = _resolve(name)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{name} ({type(exc).__name__}: {exc})")
            continue
        classes.update({obj.__name__: obj for obj in chain if inspect.isclass(obj)})
    assert missing == []
    # `Class.attr` spans of a class the guide names in full (TorchPeer.hold, ArraySpec.check, ...)
    spans = [(c, a) for c, a in _SPAN.findall(text) if c in classes]
    assert len(spans) >= 10
    assert [f"{c}.{a}" for c, a in spans if not hasattr(classes[c], a)] == []


def test_every_path_and_link_in_the_guide_exists_inside_the_repository():
    text = GUIDE.read_text(encoding="utf-8")
    assert "../" not in text  # nothing outside the repository
    paths = {p.rstrip(".") for p in _PATH.findall(text)}
    assert len(paths) >= 15, sorted(paths)
    assert [p for p in sorted(paths - PROPOSED) if not (ROOT / p).exists()] == []
    links = _LINK.findall(text)
    assert links
    for link in links:
        target = (GUIDE.parent / link.split("#")[0]).resolve()
        assert ROOT in target.parents and target.exists(), link


def test_what_the_guide_proposes_is_mentioned_and_does_not_exist_yet():
    text = GUIDE.read_text(encoding="utf-8")
    for name in PROPOSED:
        assert name in text, name
        if "/" in name:
            assert not (ROOT / name).exists(), f"{name} exists now: take it out of PROPOSED"
        else:
            try:
                spec = importlib.util.find_spec(name)
            except ModuleNotFoundError:
                spec = None
            assert spec is None, f"{name} exists now: take it out of PROPOSED"


def test_readme_and_the_design_link_the_guide():
    assert "docs/tasks.md" in (ROOT / "README.md").read_text(encoding="utf-8")
    design = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    section6 = design[design.index("## 6."):]
    assert "(tasks.md)" in section6
