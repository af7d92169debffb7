"""Every Cypher statement of the service, one ``*.cypher`` file each, loaded by name.

Kept as files (not strings in Python) so that people and LLM agents can read the queries that the
service runs, and so that every value is a parameter. See ``cypher/README.md`` for the data model.
"""

from __future__ import annotations

from functools import cache
from importlib.resources import files


@cache
def load(name: str) -> str:
    """Return the text of ``cypher/<name>.cypher`` (``name`` may contain ``/`` for sub-folders).

    Raises:
        FileNotFoundError: when no such query file exists.
    """
    resource = files(__name__).joinpath(f"{name}.cypher")
    if not resource.is_file():
        raise FileNotFoundError(f"no Cypher file named {name!r} in the cypher package")
    return resource.read_text(encoding="utf-8")


def statements(name: str) -> list[str]:
    """Split a multi-statement file (schema scripts) on ``;`` at line ends into single statements."""
    text = "\n".join(line for line in load(name).splitlines() if not line.lstrip().startswith("//"))
    return [s.strip() for s in text.split(";\n") if s.strip().rstrip(";").strip()]
