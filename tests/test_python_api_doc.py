"""docs/python-api.md's Python blocks run as they are, in order, in one namespace (the page's variables carry
from block to block, as in a notebook): a renamed function or a changed return shape breaks this test."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "python-api.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_block_reader_finds_each_block():
    assert python_blocks("a\n```python\nx = 1\n```\nb\n```bash\nls\n```\n```python\ny = x\n```\n") == ["x = 1\n", "y = x\n"]


@pytest.mark.slow
def test_the_python_api_page_runs(tmp_path, monkeypatch):
    blocks = python_blocks(PAGE.read_text())
    assert len(blocks) >= 4
    (tmp_path / "levelsets").symlink_to(ROOT / "levelsets")  # the page's paths are the repository's
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(PAGE), "exec"), namespace)
    # the training block trained the run the next block reads back
    assert namespace["status"]["state"] == "finished" and namespace["status"]["updates_done"] == 4
    assert sorted(namespace["run"].params) == [0, 1]
    assert namespace["successes"].shape[0] == 64
