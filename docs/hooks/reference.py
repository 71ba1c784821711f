"""MkDocs hook: adds the generated reference pages (components, metric names) to the build.

They are rendered by :mod:`harness.reference` from the registries and the metric names at
every build, so they exist only in the built site, never as files in ``docs/``.
"""

from __future__ import annotations

from typing import Any

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File, Files

from harness.reference import PAGES

REFERENCE_DIR = "reference"


def on_files(files: Files, config: Any) -> Files:
    """Add ``reference/<page>`` for every generated page; a file of that name in ``docs/``
    would be a hand-typed copy, so it is an error."""
    for name, render in PAGES.items():
        uri = f"{REFERENCE_DIR}/{name}"
        if files.get_file_from_path(uri) is not None:
            raise PluginError(f"docs/{uri} is generated at build time from the code; "
                              "remove the file")
        files.append(File.generated(config, uri, content=render()))
    return files
