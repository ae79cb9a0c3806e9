"""mkdocs hooks of the documentation site (``mkdocs.yml``: ``hooks``).

- The reference pages ``reference/cli.md`` and ``reference/config.md`` are generated
  here from the code at every build (:mod:`docs_reference`), never committed.
- ``changelog.md`` is the repository's ``CHANGELOG.md``, so the history has one source.
- Pages other branches add (:data:`OPTIONAL_PAGES`) are dropped from the nav, and links
  to them turned into plain text, while they are absent: the site builds with
  ``--strict`` before and after they land.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OPTIONAL_PAGES = ("models.md", "environments.md", "architecture.md", "message_passing.md")
"""Pages written on other branches; the nav lists them once they exist."""


def _reference() -> Any:
    if str(ROOT / "src") not in sys.path:
        sys.path.insert(0, str(ROOT / "src"))
    spec = importlib.util.spec_from_file_location("docs_reference", HERE / "docs_reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _absent(config: Any) -> set[str]:
    docs = Path(config["docs_dir"])
    return {p for p in OPTIONAL_PAGES if not (docs / p).exists()}


def _prune(nav: list[Any], absent: set[str]) -> list[Any]:
    out = []
    for item in nav:
        if isinstance(item, dict):
            ((title, value),) = item.items()
            if isinstance(value, list):
                value = _prune(value, absent)
                if value:
                    out.append({title: value})
            elif value not in absent:
                out.append(item)
        elif item not in absent:
            out.append(item)
    return out


def on_config(config: Any) -> Any:
    config["nav"] = _prune(config["nav"], _absent(config))
    return config


def on_files(files: Any, config: Any) -> Any:
    ref = _reference()
    generated = {
        "reference/cli.md": ref.cli_markdown(),
        "reference/config.md": ref.config_markdown(),
        "changelog.md": (ROOT / "CHANGELOG.md").read_text(),
    }
    for uri, text in generated.items():
        files.append(File.generated(config, uri, content=text))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    for name in _absent(config):
        # [text](name) or [text](../name#anchor) -> text, while the page is absent.
        markdown = re.sub(rf"\[([^\]]+)\]\((?:\.\./)?{re.escape(name)}(#[^)]*)?\)", r"\1", markdown)
    return markdown
