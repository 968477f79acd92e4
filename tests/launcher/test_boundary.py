"""The launcher names no task: it imports no task package and reaches eval/infer/export through the
task registry's tools (coteach/tasks/tools.py), as tests/runtime/test_boundary.py checks the runtime."""
import ast
from pathlib import Path

import launcher

LAUNCHER = Path(launcher.__file__).parent
FORBIDDEN = ("coteach.tasks.flow", "coteach.tasks.stereo", "coteach.tasks.toy")


def _imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args and isinstance(node.args[0], ast.Constant)):
            yield str(node.args[0].value)                      # importlib.import_module("...")


def test_launcher_imports_no_task_package():
    files = sorted(LAUNCHER.rglob("*.py"))
    names = {f.name for f in files}
    assert len(files) >= 10 and {"evaluate.py", "infer.py", "export.py"} <= names
    bad = [(f.name, m) for f in files for m in _imports(f) if m.startswith(FORBIDDEN)]
    assert bad == [], f"launcher modules import task code (declare tools in coteach/tasks instead): {bad}"


def test_the_scan_sees_imports_of_every_form(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import coteach.tasks.flow.model\nfrom coteach.tasks.stereo import tools\n"
                     "def f():\n    from coteach.tasks.toy.task import ToyTask\n"
                     "import importlib\nimportlib.import_module('coteach.tasks.flow.tools')\n")
    assert sorted(_imports(probe)) == ["coteach.tasks.flow.model", "coteach.tasks.flow.tools", "coteach.tasks.stereo",
                                       "coteach.tasks.toy.task", "importlib"]
