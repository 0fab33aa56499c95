"""results/ holds one source per result, and every path in it is relative to the repository."""

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


def _strings(obj):
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)


def test_no_absolute_path_inside_results():
    bad = []
    for path in RESULTS.rglob("*.json"):
        bad += [f"{path.relative_to(ROOT)}: {s}" for s in _strings(json.loads(path.read_text()))
                if re.match(r"^(/|[A-Za-z]:\\)", s)]
    for path in RESULTS.rglob("*.md"):
        bad += [f"{path.relative_to(ROOT)}: {m}" for m in
                re.findall(r"(?<![\w.`])/(?:work|root|home|tmp|Users)/\S+", path.read_text())]
    assert not bad, "absolute paths in results/ (make them relative to the repository): " + \
        "; ".join(bad[:5])


def test_one_table_1_and_one_table_2():
    """The paper's tables come from the study's report (and, once frozen, the final test's):
    no other file in results/ carries a Table 1 or 2."""
    holders = {p.name for p in RESULTS.glob("*.md")
               if re.search(r"^#+ .*Table [12]\b", p.read_text(), re.M)}
    assert holders <= {"study.md", "final.md"}, holders
