"""The README documents the settings once, and exactly: each ``[mekf]`` / ``[graph]`` table row is
a field of its config dataclass with the field's default, and every field has a row. The
project's documents stand on their own (no pointers outside the repository)."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from vanav.filters import MekfConfig
from vanav.graph import GraphConfig

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _table_after(heading: str) -> list[list[str]]:
    """The cells of the first Markdown table after ``heading`` (header and rule dropped)."""
    lines = README[README.index(heading):].splitlines()[1:]
    rows, started = [], False
    for ln in lines:
        if ln.startswith("|"):
            started = True
            rows.append([c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]])
        elif started:
            break
    return rows[2:]


def _default(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _parse_cell(cell: str):
    text = cell.replace("`", "")
    if text == "unset":
        return None
    return tomllib.loads(f"x = {text}")["x"]


@pytest.mark.parametrize("heading,cls", [("### `[mekf]`", MekfConfig), ("### `[graph]`", GraphConfig)])
def test_the_settings_table_is_every_field_with_its_default(heading, cls):
    rows = _table_after(heading)
    keys = [r[0].strip("`") for r in rows]
    assert keys == [f.name for f in dataclasses.fields(cls)]
    for (key, cell, meaning), f in zip(rows, dataclasses.fields(cls)):
        want = _default(f)
        got = _parse_cell(cell)
        got = tuple(got) if isinstance(want, tuple) else got
        assert got == want and type(got) is type(want), f"[{heading}] {key}: README says {cell}, the code {want!r}"
        assert meaning, key


@pytest.mark.parametrize("doc", ["README.md", "benchmarks/README.md"])
def test_the_documents_point_to_nothing_outside_the_repository(doc):
    text = (ROOT / doc).read_text(encoding="utf-8")
    assert not re.search(r"\.\./shared|interfaces\.md|sensor-suite\.md", text)
    for link in re.findall(r"\]\(([^)#]+)\)", text):  # relative links resolve inside the checkout
        if "://" not in link:
            assert (ROOT / Path(doc).parent / link).exists(), link


def test_the_readme_names_the_two_commands():
    assert ".venv/bin/vanav demo" in README
    assert ".venv/bin/python -m pytest -q" in README
