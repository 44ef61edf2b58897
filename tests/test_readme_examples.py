"""The README's Python examples run as written (with a small model in place of the demo's)."""

import pathlib
import re

import pytest

from testbed.cli import main

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"
DEMO_MODEL = "runs/demo/model"


def python_examples() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_an_env_example_and_an_agent_example():
    examples = python_examples()
    assert len(examples) == 2
    assert "gym.make" in examples[0] and DEMO_MODEL in examples[1]


def test_the_env_example_runs():
    namespace = {}
    exec(python_examples()[0], namespace)
    assert namespace["observation"].shape == (64, 64, 3)
    assert {"position", "velocity"} <= set(namespace["info"])


@pytest.fixture(scope="module")
def small_demo_model(tmp_path_factory):
    """What `testbed demo` trains, shrunk: the same id and observations, the debug preset."""
    folder = tmp_path_factory.mktemp("demo")
    data, run = folder / "data", folder / "model"
    assert main(["generate", "testbed/MountainCarRandomVelocity-v1", "--episodes", "3",
                 "--max-steps", "30", "--out", str(data)]) == 0
    assert main(["train", "testbed/MountainCarRandomVelocity-v1", "--data", str(data),
                 "--out", str(run), "--preset", "debug"]) == 0
    return run


def test_the_agent_example_acts_a_whole_episode(small_demo_model, capsys):
    example = python_examples()[1].replace(DEMO_MODEL, str(small_demo_model))
    example = example.replace("samples=100", "samples=8")  # the paper's N is slow for a test
    namespace = {}
    exec(example, namespace)
    outcome = namespace["outcome"]
    assert outcome.terminated or outcome.truncated  # a whole episode
    assert namespace["agent"].last_plan.G.shape == (2,)  # left and right
    printed = capsys.readouterr().out
    assert ("reached the flag" in printed) == bool(outcome.final_info["success"])
