"""Architecture rules that a reader relies on, checked on the source."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE = [p for d in ("hodata", "model", "benchmarks") for p in (ROOT / d).rglob("*.py")]
OUTPUT_FILES = ("manifest.json", "index.parquet", "rejects.jsonl", "shardindex.json", "objects.npz", "objects.json",
                "plan.json", "plan.parquet", "croissant.json")


def test_only_output_py_spells_the_output_file_names():
    offenders = []
    for p in CODE:
        if p.name == "output.py" and p.parent.name == "hodata":
            continue
        text = p.read_text()
        for name in OUTPUT_FILES:
            if re.search(r"[\"']" + re.escape(name) + r"[\"']", text):
                offenders.append(f"{p.relative_to(ROOT)}: {name}")
        if re.search(r"[\"']_plan[\"']", text):
            offenders.append(f"{p.relative_to(ROOT)}: _plan")
    assert not offenders, offenders


def test_comments_cite_nothing_outside_the_repository():
    """Design notes cite public sources or the project's own files, never private documents."""
    pat = re.compile(r"(model|pipeline|dexycb|ho3d|obman|fhb|mano)\.md\s*§|§\s*\d|\.\./shared")
    offenders = [f"{p.relative_to(ROOT)}:{i}" for p in CODE + list((ROOT / "tests").glob("*.py"))
                 + list((ROOT / "pipelines").glob("*")) + list((ROOT / "docs").rglob("*.md"))
                 + [ROOT / "README.md", ROOT / "CHANGELOG.md"]
                 for i, line in enumerate(p.read_text().splitlines(), 1) if p.is_file() and pat.search(line)
                 and p.name != "test_layout.py"]
    assert not offenders, offenders


def test_citations_are_in_the_docs_every_card_and_citation_cff():
    import yaml

    readme = (ROOT / "docs" / "citing.md").read_text()  # the site's citing page (the README links to it)
    for key in ("chao2021dexycb", "hampali2020honnotate", "hasson2019obman", "garcia2018fhb", "romero2017mano",
                "tse2022collaborative", "yang2022oakink"):
        assert f"{{{key}," in readme
    for card, key in (("dexycb", "chao2021dexycb"), ("ho3d", "hampali2020honnotate"), ("obman", "hasson2019obman"),
                      ("fhb", "garcia2018fhb"), ("oakink", "yang2022oakink")):
        text = (ROOT / "data_cards" / f"{card}.md").read_text()
        assert "```bibtex" in text and f"{{{key}," in text
        block = text.split("```bibtex", 1)[1].split("```", 1)[0]
        assert block.count("{") == block.count("}")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and any("Tse" in str(r) for r in cff["references"])
