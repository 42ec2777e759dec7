"""Every design note the code cites is in the repository, and every section it names exists."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for pkg in ("qbot_runtime", "sim_backend", "drivers", "tests") for p in (ROOT / pkg).rglob("*")
           if p.suffix in (".py", ".xml")] + [ROOT / "README.md"]
CITE = re.compile(r"docs/([\w.-]+\.md)(?:\s+section\s+(\d+))?")


def test_every_cited_design_note_and_section_exists():
    cited = []
    for path in SOURCES:
        for m in CITE.finditer(path.read_text()):
            cited.append((path.relative_to(ROOT), m[1], m[2]))
    assert cited, "no citation found: the pattern is wrong"
    missing = []
    for where, name, section in cited:
        doc = ROOT / "docs" / name
        if not doc.is_file():
            missing.append((str(where), name))
        elif section and not re.search(rf"^## {section}\. ", doc.read_text(), re.M):
            missing.append((str(where), f"{name} section {section}"))
    assert missing == []


def test_no_citation_of_a_design_file_outside_the_repository():
    stale = [str(p.relative_to(ROOT)) for p in SOURCES if p.name != "test_docs.py" and "DESIGN.md" in p.read_text()]
    assert stale == []
