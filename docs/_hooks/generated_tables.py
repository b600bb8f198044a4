"""MkDocs hook: tables generated from the code and the recipes, so that the pages cannot drift from them.

Placeholders in the Markdown sources (each replaced by a Markdown table at build time):

- ``<!-- generated:flow-settings -->``: ``FlowAdministrator``'s named settings, the ``SETTINGS`` literal of
  ``sb3_crowdswitch/flows/administrator.py`` (read with ``ast``: nothing is imported, no torch needed);
- ``<!-- generated:reproduce-presets -->``: the presets of ``zoo/experiments/reproduce.yml``.

A placeholder whose source cannot be read fails the build instead of leaving a stale table.
"""

from __future__ import annotations

import ast
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
ADMINISTRATOR = ROOT / "sb3_crowdswitch" / "flows" / "administrator.py"
REPRODUCE = ROOT / "zoo" / "experiments" / "reproduce.yml"


def _literal(path: Path, name: str):
    """The value of the module-level literal ``name = ...`` in ``path``."""
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = node.targets[0]
        elif isinstance(node, ast.AnnAssign):
            target = node.target
        else:
            continue
        if isinstance(target, ast.Name) and target.id == name and node.value is not None:
            return ast.literal_eval(node.value)
    raise ValueError(f"no module-level literal {name!r} in {path}")


def _cell(value) -> str:
    if value is None:
        return "`None`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, list | tuple):
        return ", ".join(_cell(v) for v in value)
    if isinstance(value, dict):
        return "; ".join(f"{k}: {_cell(v)}" for k, v in value.items()) or "`{}`"
    return f"`{value}`"


def _table(columns: dict[str, dict], first: str) -> str:
    keys: list[str] = []
    for entry in columns.values():
        keys += [k for k in entry if k not in keys]
    lines = [f"| {first} | " + " | ".join(f"`{c}`" for c in columns) + " |"]
    lines.append("|---" * (len(columns) + 1) + "|")
    for key in keys:
        cells = [_cell(entry[key]) if key in entry else "" for entry in columns.values()]
        lines.append(f"| `{key}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def flow_settings_table() -> str:
    return _table(_literal(ADMINISTRATOR, "SETTINGS"), "option")


def reproduce_presets_table() -> str:
    recipe = yaml.safe_load(REPRODUCE.read_text(encoding="utf-8"))
    return _table(recipe["presets"], "key")


GENERATORS = {
    "<!-- generated:flow-settings -->": flow_settings_table,
    "<!-- generated:reproduce-presets -->": reproduce_presets_table,
}


def on_page_markdown(markdown: str, **kwargs) -> str:
    for placeholder, generate in GENERATORS.items():
        if placeholder in markdown:
            markdown = markdown.replace(placeholder, generate())
    return markdown
