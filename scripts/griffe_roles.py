"""A griffe extension for the API pages (``extensions:`` of mkdocstrings in mkdocs.yml).

The docstrings are written with Sphinx roles (``:func:`euler_sample```, ``:class:`~aml.flow.
TimeSampler```), which mkdocstrings' Google-style rendering would print as raw text. Each role
becomes an optional cross-reference (``<autoref optional>``): a link where the target has an
API entry, plain code where it has none, never a broken build. An unqualified name is taken
from the object's own class (for ``:meth:`` and ``:attr:``) or module. ``Example:`` sections are
read as ``Examples:``, so that their ``>>>`` lines render as code, not as nested quotes.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(func|class|meth|mod|data|attr|exc|obj):`(~?)([\w.]+?)(\(\))?`")
EXAMPLE = re.compile(r"^(\s*)Example:\s*$", re.M)
PACKAGES = ("aml", "g3t", "fusion", "geometry", "examples", "torch", "numpy")


def _lookup(scope: griffe.Object, dotted: str) -> str | None:
    """The path of ``dotted`` seen from ``scope`` (a member, or an imported alias), if any."""
    head, _, rest = dotted.partition(".")
    member = scope.members.get(head)
    if member is None:
        return None
    try:
        path = member.target_path if member.is_alias else member.path
    except Exception:  # an alias whose target is not loaded
        return None
    return f"{path}.{rest}" if rest else path


def _target(role: str, name: str, obj: griffe.Object) -> str:
    if name.split(".")[0] in PACKAGES:
        return name
    owner = obj if obj.is_class else obj.parent
    scopes = [owner] if owner is not None and owner.is_class else []
    scopes.append(obj.module)
    for scope in scopes:
        if (found := _lookup(scope, name)) is not None:
            return found
    if role in ("meth", "attr") and "." not in name and scopes[0].is_class:
        return f"{scopes[0].path}.{name}"
    return f"{obj.module.path}.{name}"


def convert(text: str, obj: griffe.Object) -> str:
    """``text`` with its Sphinx roles as optional cross-references and ``Example:`` as
    ``Examples:``."""

    def ref(match: re.Match) -> str:
        role, tilde, name, call = match.groups()
        shown = (name.rsplit(".", 1)[-1] if tilde else name) + (call or "")
        target = _target(role, name, obj)
        return f'<autoref identifier="{target}" optional><code>{shown}</code></autoref>'

    return EXAMPLE.sub(r"\1Examples:", ROLE.sub(ref, text))


def _walk(obj: griffe.Object):
    yield obj
    for member in obj.members.values():
        if not member.is_alias:
            yield from _walk(member)


class SphinxRoles(griffe.Extension):
    """Rewrite the docstrings of a loaded package (:func:`convert`), once all its modules are
    there, so that names imported from elsewhere resolve."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        for obj in _walk(pkg):
            if obj.docstring is not None:
                obj.docstring.value = convert(obj.docstring.value, obj)
