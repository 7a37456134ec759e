"""mkdocs hook: the docstrings' Sphinx roles (``:func:`~jaxmpc.name```) shown as code names.

mkdocstrings renders the docstrings as Markdown, where a role stays as literal text;
this keeps the docstrings readable under ``help()`` and the pages readable too.
"""

import re

_ROLE = re.compile(r":(?:func|class|mod|meth|attr|data|obj|exc):<code>(~?)([^<]+)</code>")


def _name(match):
    short, target = match.groups()
    return f"<code>{target.rsplit('.', 1)[-1] if short else target}</code>"


def on_page_content(html, **kwargs):
    """Replace each rendered role by the name it refers to, in code."""
    return _ROLE.sub(_name, html)
