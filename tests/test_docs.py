"""Every ```python block in docs/*.md is a worked example; each page's blocks run in order."""

import os
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
PAGES = sorted(p for p in DOCS.glob("*.md") if "```python" in p.read_text())


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_doc_examples_run(page, tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)


def test_every_docs_page_is_linked_from_readme():
    readme = (DOCS.parent / "README.md").read_text()
    for p in DOCS.glob("*.md"):
        assert f"docs/{p.name}" in readme, p.name
    assert os.path.exists(DOCS.parent / "configs" / "README.md")
