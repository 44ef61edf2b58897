"""The README's and the docs' links lead somewhere: a file that exists, a heading it has."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
         *sorted((ROOT / "results").glob("*.md"))]


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces as dashes."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(page: pathlib.Path) -> set[str]:
    """The anchors of a page's headings, outside fenced code."""
    anchors, fenced = set(), False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif line.startswith("#") and not fenced:
            anchors.add(github_anchor(line.lstrip("#")))
    return anchors


def local_links(page: pathlib.Path) -> list[tuple[pathlib.Path, str]]:
    """(target file, anchor or '') of every relative markdown link on a page."""
    links = []
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        links.append(((page.parent / path).resolve() if path else page, anchor))
    return links


def test_every_relative_link_names_a_file_and_a_heading_it_has():
    broken = []
    for page in PAGES:
        for target, anchor in local_links(page):
            if not target.exists():
                broken.append(f"{page.name}: {target} does not exist")
            elif anchor and target.suffix == ".md" and anchor not in headings(target):
                broken.append(f"{page.name}: {target.name} has no heading #{anchor}")
    assert broken == []


def test_the_readme_is_a_front_page_that_links_every_docs_page():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150
    linked = {target for target, _ in local_links(ROOT / "README.md")}
    assert sorted(p.name for p in (ROOT / "docs").glob("*.md") if p not in linked) == []


def test_every_docs_page_links_back_to_the_readme():
    for page in (ROOT / "docs").glob("*.md"):
        assert (ROOT / "README.md", "") in local_links(page), page.name


def test_the_anchor_follows_githubs_rule():
    assert github_anchor(" Benchmark (this machine: 2 cores, llvmpipe)") == \
        "benchmark-this-machine-2-cores-llvmpipe"
    assert github_anchor("The mountain car is physics, not Moore's equations") == \
        "the-mountain-car-is-physics-not-moores-equations"


def test_the_environments_page_is_rendered_from_the_docstrings_as_they_are():
    import runpy

    script = runpy.run_path(str(ROOT / "scripts" / "environment_docs.py"))
    assert (ROOT / "docs" / "environments.md").read_text() == script["page"]()
    for section in ("Description", "Action Space", "Observation Space", "Rewards",
                    "Starting State", "Episode End", "Arguments", "Version History"):
        assert (ROOT / "docs" / "environments.md").read_text().count(f"### {section}\n") == 3
