"""MkDocs hook: render the Sphinx roles used in the package's docstrings as plain code.

The docstrings follow SB3's Sphinx style (``:class:`~crowdsim.scenarios.Scenario```); mkdocstrings renders
them as Markdown, which leaves ``:class:`` in front of the code span. This hook removes the role prefix
(and shortens ``~a.b.C`` to ``C``, as Sphinx does) in the generated HTML.
"""

from __future__ import annotations

import re

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const):<code>(~?)([^<]*)</code>")


def _replace(match: re.Match) -> str:
    tilde, target = match.groups()
    return f"<code>{target.rsplit('.', 1)[-1] if tilde else target}</code>"


def on_page_content(html: str, **kwargs) -> str:
    return _ROLE.sub(_replace, html)
