"""Reading a docs page whose code blocks and contract table the tests run and check
(``tests/test_adding_an_environment.py``, ``tests/test_adding_an_algorithm.py``)."""

from __future__ import annotations

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def text(page: str) -> str:
    with open(page) as f:
        return f.read()


def tagged_block(page: str, tag: str) -> str:
    """The page's one ```python <tag> block."""
    blocks = re.findall(rf"```python {tag}\n(.*?)```", text(page), re.S)
    assert len(blocks) == 1, f"the page must hold exactly one ```python {tag} block"
    return blocks[0]


def python_blocks(page: str) -> list[str]:
    return re.findall(r"```python[^\n]*\n(.*?)```", text(page), re.S)


def contract_rows(page: str) -> list[list[str]]:
    """The cells of the table under '## The contract' (header and rule dropped)."""
    section = text(page).split("## The contract", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split(" | ")] for ln in lines[2:]]


def member(cell: str) -> str:
    """``reset(rng, task_params=None)`` -> ``reset``."""
    return re.match(r"`(\w+)", cell).group(1)


def source_path(path: str) -> str:
    """A path as a page writes it: under ``pair_jax/`` or from the repository root."""
    for base in (os.path.join(ROOT, "pair_jax"), ROOT):
        if os.path.exists(os.path.join(base, path)):
            return os.path.join(base, path)
    raise AssertionError(f"the page names {path}, which does not exist")


def readers_that_do_not_read(page: str, column: int) -> list[str]:
    """Each ``path.py`` named in a row's readers ``column`` that never names the row's
    member."""
    wrong = []
    for row in contract_rows(page):
        name = member(row[0])
        for path in re.findall(r"`([\w/]+\.py)`", row[column]):
            with open(source_path(path)) as f:
                if name not in f.read():
                    wrong.append(f"{path} is named as a reader of {name} but never names it")
    return wrong
