"""The documentation shipped with the package: ``needlefuse docs [TOPIC]``.

The repository's ``docs/`` folder is installed as the data package
``needlefuse.docs`` (pyproject.toml: its Markdown files and figures), so a
user who installed needlefuse with pip has every page the help texts point
at.  In a source tree that is not installed the ``docs/`` folder next to
``cli/`` is used.
"""

from __future__ import annotations

import re
from importlib import resources
from importlib.abc import Traversable
from pathlib import Path

__all__ = ["docs_folder", "read_topic", "topics"]

_TITLE = re.compile(r"^#\s+(.+?)\s*$", re.MULTILINE)


def docs_folder() -> Traversable:
    """Where the shipped docs are: the ``needlefuse.docs`` package, else the source tree's ``docs/``."""
    try:
        folder = resources.files("needlefuse.docs")
        if folder.joinpath("tutorial.md").is_file():
            return folder
    except ModuleNotFoundError:  # pragma: no cover - not installed with the docs
        pass
    return Path(__file__).resolve().parent.parent / "docs"


def topics() -> dict[str, str]:
    """Every topic (a page's file name without ``.md``) and the page's title, sorted by topic.

    Examples
    --------
    >>> t = topics()
    >>> "stream" in t and "import" in t and "tutorial" in t
    True
    """
    found = {}
    for entry in docs_folder().iterdir():
        if entry.name.endswith(".md") and entry.is_file():
            text = entry.read_text(encoding="utf-8")
            m = _TITLE.search(text)
            found[entry.name[:-3]] = m.group(1).replace("`", "") if m else entry.name
    return dict(sorted(found.items()))


def read_topic(topic: str) -> str:
    """The Markdown text of ``topic`` (``stream``, ``stream.md`` and ``docs/stream.md`` alike).

    Raises
    ------
    KeyError
        An unknown topic (the message lists the known ones).
    """
    name = topic.strip()
    name = name.removeprefix("docs/").removesuffix(".md")
    known = topics()
    if name not in known:
        raise KeyError(f"no such topic {topic!r}; topics: {', '.join(known)}")
    return docs_folder().joinpath(f"{name}.md").read_text(encoding="utf-8")
