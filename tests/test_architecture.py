"""The house's rules, checked: the layer contracts, one episode loop, and imports that
configure nothing."""

import ast
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("testbed", "tasks", "training", "viz")
LINT_IMPORTS = pathlib.Path(sys.executable).parent / "lint-imports"


def _lint_imports(cwd: pathlib.Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_every_layer_contract_is_kept():
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("testbed/datasets.py", "import tasks", "The data layer imports no task"),
    ("training/model.py", "import mujoco", "Training never imports MuJoCo"),
    ("testbed/physics.py", "import training", "The simulation core imports no task"),
    ("viz/recording.py", "import mujoco", "Viz imports no task"),
])
def test_a_broken_rule_breaks_its_contract(tmp_path, module, line, contract):
    """The contracts can fail: one forbidden import added to a copy of the tree is caught."""
    for name in PACKAGES:
        shutil.copytree(ROOT / name, tmp_path / name,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    with open(tmp_path / module, "a") as file:
        file.write(f"\n{line}  # noqa\n")
    result = _lint_imports(tmp_path)
    assert result.returncode != 0
    broken = [text for text in result.stdout.split("\n\n") if "BROKEN" in text]
    assert any(contract in text for text in broken), result.stdout


def _step_calls(path: pathlib.Path) -> list[int]:
    """Lines of ``<something env-like>.step(...)`` calls in ``path``."""
    source = path.read_text()
    lines = []
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "step"):
            receiver = ast.get_source_segment(source, node.func.value) or ""
            if "env" in receiver.lower():
                lines.append(node.lineno)
    return lines


def test_environments_are_stepped_only_by_the_episode_driver():
    steps = {str(path.relative_to(ROOT)): _step_calls(path)
             for folder in (*PACKAGES, "scripts") for path in sorted((ROOT / folder).rglob("*.py"))}
    outside = {path: lines for path, lines in steps.items()
               if lines and path != "testbed/episodes.py"}
    assert not outside, f"env.step( outside the driver (testbed.episodes.run_episode): {outside}"
    assert steps["testbed/episodes.py"], "the driver itself steps the env"


def test_the_step_finder_sees_a_loop_of_its_own(tmp_path):
    looped = tmp_path / "loop.py"
    looped.write_text("def f(env, a):\n    return env.step(a)\n")
    assert _step_calls(looped) == [2]


LIGHT_MODULES = ("testbed", "testbed.atomic", "testbed.faults", "testbed.datasets",
                 "testbed.episodes", "testbed.policies", "training", "training.presets",
                 "training.runs", "viz.recording", "testbed.cli")


def test_importing_the_light_modules_neither_imports_mujoco_nor_chooses_a_backend():
    code = ("import os, sys\n"
            f"for name in {LIGHT_MODULES!r}:\n"
            "    __import__(name)\n"
            "heavy = [m for m in ('mujoco', 'dm_control', 'OpenGL') if m in sys.modules]\n"
            "print(heavy, os.environ.get('MUJOCO_GL'), os.environ.get('PYOPENGL_PLATFORM'))\n")
    env = {key: value for key, value in os.environ.items()
           if key not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=env, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["[]", "None", "None"]


def test_importing_a_task_chooses_the_backend_before_mujoco():
    code = ("import os, sys\nimport tasks\nassert 'mujoco' not in sys.modules\n"
            "import tasks.mountain_car\nprint(os.environ['MUJOCO_GL'])\n")
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=env, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() in ("egl", "osmesa", "disable")
