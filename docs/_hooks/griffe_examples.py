"""griffe extension: make the package's reStructuredText-flavoured docstrings render well as Markdown.

- ``Example:`` sections (singular, as TorchRL writes them) become Google-style ``Examples:`` sections: griffe's
  Google parser only recognises the plural, whose ``>>>`` lines it renders as Python code. Without this the
  singular form becomes a plain admonition and its ``>>>`` lines render as Markdown block quotes.
- Sphinx roles (``:class:`~torchrl_ood.x.Y```, ``:func:`make_env```) become links to the API page of the object
  when it is documented on the site (an *optional* cross-reference: no link, and no warning, when it is not),
  shown as code; ``~`` keeps only the last component of the name, as in Sphinx.
"""
from __future__ import annotations

import re

import griffe

_SINGULAR = re.compile(r"^(\s*)Example:[ \t]*$", re.MULTILINE)
_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj):`(?P<tilde>~?)(?P<name>[\w.]+)(?:\(\))?`")


def _target(obj, name: str) -> str | None:
    if name.startswith("torchrl_ood."):
        return name
    head, _, rest = name.partition(".")
    try:
        path = obj.resolve(head)
    except Exception:  # noqa: BLE001 - griffe raises NameResolutionError and others; unresolved = plain code
        return None
    return f"{path}.{rest}" if rest else path


def _convert_roles(obj, text: str) -> str:
    def replace(match: re.Match) -> str:
        name = match.group("name")
        title = name.rsplit(".", 1)[-1] if match.group("tilde") else name
        target = _target(obj, name)
        if target is None or not target.startswith("torchrl_ood"):
            return f"`{title}`"
        return f'<autoref identifier="{target}" optional><code>{title}</code></autoref>'

    return _ROLE.sub(replace, text)


class ExampleSections(griffe.Extension):
    def on_object(self, *, obj, loader, **kwargs):  # noqa: ARG002 - griffe's hook signature
        docstring = getattr(obj, "docstring", None)
        if docstring is None:
            return
        value = docstring.value
        if "Example:" in value:
            value = _SINGULAR.sub(r"\1Examples:", value)
        if ":`" in value:
            value = _convert_roles(obj, value)
        docstring.value = value
