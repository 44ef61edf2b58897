"""The README's links within itself lead somewhere."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces as dashes."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_link_to_a_readme_section_names_a_heading():
    text = README.read_text()
    headings = {github_anchor(line.lstrip("#")) for line in text.splitlines()
                if line.startswith("#")}
    links = re.findall(r"\]\(#([^)]+)\)", text)
    assert len(links) >= 10  # the contents line at least
    assert sorted(set(links) - headings) == []


def test_the_anchor_follows_githubs_rule():
    assert github_anchor(" Benchmark (this machine: 2 cores, llvmpipe)") == \
        "benchmark-this-machine-2-cores-llvmpipe"
    assert github_anchor("The mountain car is physics, not Moore's equations") == \
        "the-mountain-car-is-physics-not-moores-equations"
