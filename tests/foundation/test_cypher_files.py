"""Every Cypher file loads, and none formats values into the query text."""

from __future__ import annotations

import re
from importlib.resources import files

import pytest

import cypher


def _all_cypher_names() -> list[str]:
    root = files("cypher")
    names = []
    for path in sorted(__import__("pathlib").Path(str(root)).rglob("*.cypher")):
        names.append(str(path.relative_to(str(root)).with_suffix("")))
    return names


def test_load_unknown_name_says_which() -> None:
    with pytest.raises(FileNotFoundError, match="no_such_query"):
        cypher.load("no_such_query")


@pytest.mark.parametrize("name", _all_cypher_names())
def test_query_files_use_parameters_not_python_formatting(name: str) -> None:
    text = cypher.load(name)
    assert text.strip(), f"{name}.cypher is empty"
    # Python format fields or %-formatting would mean values are pasted into the query text.
    assert not re.search(r"(?<![{\w`]){[a-z_]+}(?!})", text), f"{name}.cypher has a format field"
    assert "%s" not in text and "%(" not in text
