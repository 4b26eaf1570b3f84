"""griffe extension: read the package's ``Example:`` docstring sections as Google-style ``Examples:`` sections.

The package's docstrings say ``Example:`` (singular, as TorchRL's do); griffe's Google parser only turns the plural
form into an examples section, whose ``>>>`` lines it renders as Python code. Without this extension the singular
form becomes a plain admonition and its ``>>>`` lines render as Markdown block quotes.
"""
from __future__ import annotations

import re

import griffe

_SINGULAR = re.compile(r"^(\s*)Example:[ \t]*$", re.MULTILINE)


class ExampleSections(griffe.Extension):
    def on_object(self, *, obj, loader, **kwargs):  # noqa: ARG002 - griffe's hook signature
        docstring = getattr(obj, "docstring", None)
        if docstring is not None and "Example:" in docstring.value:
            docstring.value = _SINGULAR.sub(r"\1Examples:", docstring.value)
