"""The documentation stands alone and stays a reference: sizes, paths, citations.

Pure file reads: no JAX, no environment.
"""

import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_BYTES = 40_000
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
NOTES = sorted((ROOT / "results").glob("study_notes*.md"))
CODE = sorted(p for d in ("sgrl", "experiments", "tests") for p in (ROOT / d).rglob("*.py"))
COMMIT_STORY = re.compile(r"commits? `?[0-9a-f]{7}")
LINK = re.compile(r"\]\(([^)\s]+)\)")
REPO_PATH = re.compile(r"`((?:docs|results)/[\w./-]+)`|\b((?:docs|results)/[\w/-]+\.md)\b")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_every_doc_is_at_most_40000_bytes():
    big = {_rel(p): p.stat().st_size for p in DOCS + NOTES if p.stat().st_size > MAX_BYTES}
    assert not big, f"split or shorten (at most {MAX_BYTES} bytes each): {big}"


def test_every_link_and_repo_path_in_the_docs_exists():
    missing = []
    for doc in DOCS:
        text = doc.read_text()
        for target in LINK.findall(text):
            path = target.split("#")[0]
            if path and not re.match(r"[a-z]+:", path) and not (
                    (doc.parent / path).exists() or (ROOT / path).exists()):
                missing.append(f"{_rel(doc)}: ]({target})")
        for path in (a or b for a, b in REPO_PATH.findall(text)):
            path = path.rstrip(".")
            if not (ROOT / path).exists():
                missing.append(f"{_rel(doc)}: {path}")
    assert not missing, "paths that do not exist: " + "; ".join(missing)


def test_the_design_is_cited_inside_the_repository():
    outside = "DESIGN" + ".md"  # not spelled out, so that this file does not cite it
    files = DOCS + NOTES + [p for p in CODE if p.parts[-2] != "tests"]
    cites = [_rel(p) for p in files if outside in p.read_text()]
    assert not cites, f"cite docs/design.md, not {outside}: {cites}"


def _comments(path: Path) -> str:
    """The comments and string literals (docstrings included) of a Python file."""
    kinds = (tokenize.COMMENT, tokenize.STRING)
    tokens = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
    return "\n".join(t.string for t in tokens if t.type in kinds)


def test_no_doc_or_comment_tells_a_commit_story():
    found = [f"{_rel(p)}: {m}" for p in DOCS + NOTES
             for m in COMMIT_STORY.findall(p.read_text())]
    found += [f"{_rel(p)}: {m}" for p in CODE for m in COMMIT_STORY.findall(_comments(p))]
    assert not found, "say what is true now, not which commit did it: " + "; ".join(found)
