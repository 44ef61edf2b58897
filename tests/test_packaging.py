"""A non-editable wheel carries every MJCF file, so installed tasks find their scenes; the
code keeps the lint rules pyproject declares."""

import pathlib
import subprocess
import sys
import zipfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_wheel_ships_every_asset_and_the_console_script(tmp_path):
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                             str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    wheel = next(tmp_path.glob("aif_testbed-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for xml in (ROOT / "assets").rglob("*.xml"):
        assert f"testbed/assets/{xml.relative_to(ROOT / 'assets').as_posix()}" in names
    for package in ("testbed", "tasks", "training", "viz"):
        assert f"{package}/__init__.py" in names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "testbed = testbed.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_the_code_passes_the_linter_it_declares():
    """``ruff check`` with pyproject's settings: the style the code keeps, kept by CI."""
    ruff = pathlib.Path(sys.executable).with_name("ruff")  # the dev extra's, as setup installs
    result = subprocess.run([str(ruff), "check", "--output-format", "concise", str(ROOT)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
