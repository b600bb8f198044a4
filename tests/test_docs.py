"""The documentation site builds without warnings, its code examples compile, and CITATION.cff is valid.

Nothing here touches the network: mkdocs builds offline, and CITATION.cff is checked against the CFF 1.2.0
JSON schema vendored in ``docs/schemas/`` (with ``jsonschema``) and with ``cffconvert`` when either is
installed; the required keys are always checked.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
CITATION = ROOT / "CITATION.cff"
CFF_SCHEMA = DOCS / "schemas" / "cff-1.2.0.schema.json"
DOCS_MODULES = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
PYTHON_BLOCK = re.compile(r"^```python[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
# the DOI pattern of the CFF 1.2.0 schema
DOI = re.compile(r"10\.\d{4,9}(\.\d+)?/[A-Za-z0-9:/_;\-\.\(\)\[\]\\]+")


def _missing(*modules: str) -> list[str]:
    missing = []
    for name in modules:
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:  # a parent package is missing
            found = False
        if not found:
            missing.append(name)
    return missing


# ------------------------------------------------------------------------------------------------ site
def test_mkdocs_build_strict(tmp_path):
    missing = _missing(*DOCS_MODULES)
    if missing:
        pytest.skip(
            f"documentation tools not installed ({', '.join(missing)}): "
            "pip install mkdocs mkdocs-material 'mkdocstrings[python]'"
        )
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml")]
        + ["--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert result.returncode == 0, (
        f"mkdocs build --strict exited {result.returncode}:\n{result.stdout[-4000:]}\n{result.stderr[-8000:]}"
    )
    assert (site / "index.html").is_file()
    assert (site / "api" / "switching.html").is_file()  # the API pages were generated


def _python_blocks(page: Path) -> list[str]:
    return PYTHON_BLOCK.findall(page.read_text(encoding="utf-8"))


def test_quickstart_python_blocks_compile():
    blocks = _python_blocks(DOCS / "quickstart.md")
    assert blocks, "docs/quickstart.md has no python code block"
    for k, code in enumerate(blocks):
        compile(code, f"docs/quickstart.md, python block {k + 1}", "exec")


@pytest.mark.parametrize("page", sorted(p.name for p in DOCS.glob("*.md")))
def test_every_python_block_of_the_docs_compiles(page):
    for k, code in enumerate(_python_blocks(DOCS / page)):
        compile(code, f"docs/{page}, python block {k + 1}", "exec")


# -------------------------------------------------------------------------------------------- citation
def _citation() -> dict:
    return yaml.safe_load(CITATION.read_text(encoding="utf-8"))


def test_citation_cff_required_keys():
    cff = _citation()
    assert cff["cff-version"] == "1.2.0"
    for key in ("message", "title", "authors"):  # required by CFF 1.2.0
        assert cff.get(key), f"CITATION.cff lacks {key!r}"
    assert all(isinstance(a, dict) and ("name" in a or "family-names" in a) for a in cff["authors"])
    assert cff["title"] == "sb3-crowdswitch" and cff["license"] == "MIT"
    version = re.search(r'^version\s*=\s*"([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.MULTILINE)
    assert version is not None and str(cff["version"]) == version.group(1), (
        "CITATION.cff and pyproject differ"
    )
    assert isinstance(cff["date-released"], str) and re.fullmatch(r"\d{4}-\d{2}-\d{2}", cff["date-released"])
    assert cff["keywords"] and all(isinstance(k, str) for k in cff["keywords"])

    paper = cff["preferred-citation"]
    for key in ("type", "title", "authors"):  # required of a reference
        assert paper.get(key), f"preferred-citation lacks {key!r}"
    assert paper["type"] == "conference-paper"
    assert [a["family-names"] for a in paper["authors"]] == ["Matsumoto", "Hyodo", "Kurazume"]
    assert DOI.fullmatch(paper["doi"]) and paper["doi"] == "10.1109/IROS58592.2024.10802676"
    assert "IROS" in paper["conference"]["name"]


def test_citation_cff_matches_the_vendored_cff_1_2_0_schema():
    jsonschema = pytest.importorskip(
        "jsonschema", reason="jsonschema is not installed (pip install jsonschema)"
    )
    schema = json.loads(CFF_SCHEMA.read_text(encoding="utf-8"))
    assert schema["$id"] == "https://citation-file-format.github.io/1.2.0/schema.json"
    validator = jsonschema.Draft7Validator(schema, format_checker=jsonschema.FormatChecker())
    cff = _citation()
    errors = [f"{'/'.join(map(str, e.path))}: {e.message}" for e in validator.iter_errors(cff)]
    assert not errors, "CITATION.cff does not match the CFF 1.2.0 schema:\n" + "\n".join(errors)
    # the check has teeth
    broken = copy.deepcopy(cff)
    del broken["authors"]
    broken["preferred-citation"]["doi"] = "not-a-doi"
    assert len(list(validator.iter_errors(broken))) >= 2


def test_citation_cff_validates_with_cffconvert():
    if not _missing("cffconvert"):
        from cffconvert.cli.create_citation import create_citation

        create_citation(str(CITATION), None).validate()  # raises on an invalid file
        return
    executable = shutil.which("cffconvert")
    if executable is None:
        pytest.skip("cffconvert is not installed (pip install cffconvert==2.0.0, best in its own venv)")
    result = subprocess.run(
        [executable, "--validate", "--infile", str(CITATION)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout + result.stderr
