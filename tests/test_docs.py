"""The docs that name code stay true: docs/model.md's file:line links, the numbered sections of
docs/conventions.md that code and docs cite as "conventions §N"."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"`([\w.]+)` \(\[`([\w/.]+\.py):(\d+)`\]\(\.\./([\w/.]+\.py)#L(\d+)\)\)")


def test_every_function_link_of_the_model_page_points_at_its_definition() -> None:
    text = (ROOT / "docs" / "model.md").read_text(encoding="utf-8")
    links = LINK.findall(text)
    assert len(links) >= 20
    for name, shown, line, target, anchor in links:
        assert shown == target and line == anchor, (name, shown, target)
        source = (ROOT / target).read_text(encoding="utf-8").splitlines()
        defined = source[int(line) - 1].strip()
        short = name.rsplit(".", 1)[-1]
        assert defined.startswith((f"def {short}(", f"class {short}(", f"class {short}:")), (
            f"docs/model.md: {name} is not at {target}:{line} (found {defined!r}); "
            "update the line number"
        )


def _sections() -> list[tuple[int, str]]:
    text = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    return [(int(n), title) for n, title in re.findall(r"^## (\d+)\. (.+)$", text, re.M)]


def test_conventions_sections_are_numbered_like_the_citations_expect() -> None:
    sections = _sections()
    assert [n for n, _ in sections] == [1, 2, 3, 4, 5, 6]
    titles = dict(sections)
    assert titles[1].startswith("Units and names") and titles[6].startswith("Errata")
    assert titles[4] == "Data files" and titles[5].startswith("Metrics")


def test_conventions_citations_name_existing_sections() -> None:
    numbers = {n for n, _ in _sections()}
    files = [*ROOT.glob("hpinn/**/*.py"), *ROOT.glob("app/**/*.py"), *ROOT.glob("docs/*.md")]
    cited = {
        (path.relative_to(ROOT).as_posix(), int(n))
        for path in files
        for n in re.findall(r"conventions §(\d+)", path.read_text(encoding="utf-8"))
    }
    assert cited, "nothing cites the conventions"
    assert {c for c in cited if c[1] not in numbers} == set()


def test_readme_links_the_model_and_conventions_pages() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "docs/model.md" in readme and "docs/conventions.md" in readme
