"""docs/rig-toml.md documents every key of rig.config.RigConfig, and its annotated example is a valid rig.toml."""

from __future__ import annotations

import re
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from rig.config import RigConfig, load_config

DOC = Path(__file__).resolve().parents[1] / "docs" / "rig-toml.md"
INTERNAL = {"source"}  # set by the loader, not a key of the file
VIEW_SECTION = "rXcY"  # how the doc names the per-view tables: [cameras.views.rXcY]


def _nested_model(annotation: typing.Any) -> tuple[type[BaseModel], bool] | None:
    """(model, is_dict_of_models) when a field holds a section (a model or a dict of models), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, False
    if typing.get_origin(annotation) is dict:
        value = typing.get_args(annotation)[1]
        if isinstance(value, type) and issubclass(value, BaseModel):
            return value, True
    return None


def _sections(model: type[BaseModel] = RigConfig, prefix: str = "") -> dict[str, list[str]]:
    """{section name as in TOML: [its keys]} for every section under `model`, walked recursively."""
    found: dict[str, list[str]] = {}
    if prefix:
        found[prefix] = [name for name in model.model_fields if name not in INTERNAL]
    for name, field in model.model_fields.items():
        if name in INTERNAL:
            continue
        nested = _nested_model(field.annotation)
        if nested is not None:
            child, is_dict = nested
            path = f"{prefix}.{name}" if prefix else name
            found.update(_sections(child, f"{path}.{VIEW_SECTION}" if is_dict else path))
    return found


SECTIONS = _sections()


def _doc_tables() -> dict[str, list[str]]:
    """{section: [the backticked keys in the first column of its table]} from headings like ## `[sim.timing]`."""
    tables: dict[str, list[str]] = {}
    current: str | None = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        heading = re.match(r"^#+\s+`\[([^\]]+)\]`\s*$", line)
        if heading:
            current = heading.group(1)
            tables[current] = []
        elif line.startswith("#"):
            current = None
        elif current is not None and line.startswith("|"):
            key = re.match(r"^\|\s*`([^`]+)`\s*\|", line)
            if key:
                tables[current].append(key.group(1))
    return tables


def test_the_walk_finds_every_section() -> None:
    """Guards the walk itself: the known sections are all found (a broken walk would pass the other tests)."""
    assert {"rig", "cameras", f"cameras.views.{VIEW_SECTION}", "turntable", "sim", "sim.timing", "sim.faults"} <= set(
        SECTIONS
    )
    assert "exposure_us" in SECTIONS[f"cameras.views.{VIEW_SECTION}"]


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_every_key_is_documented_in_its_section_table(section: str) -> None:
    tables = _doc_tables()
    assert section in tables, f"docs/rig-toml.md has no table headed `[{section}]`"
    missing = [key for key in SECTIONS[section] if key not in tables[section]]
    assert not missing, f"docs/rig-toml.md: [{section}] table lacks {missing}"


def test_no_documented_key_is_unknown_to_the_code() -> None:
    tables = _doc_tables()
    stale = {s: [k for k in keys if k not in SECTIONS.get(s, [])] for s, keys in tables.items()}
    assert not {s: k for s, k in stale.items() if k}, f"docs/rig-toml.md documents keys the code lacks: {stale}"


def test_annotated_example_is_a_valid_rig_toml(tmp_path: Path) -> None:
    block = re.search(r"^```toml\n(.*?)^```", DOC.read_text(encoding="utf-8"), re.DOTALL | re.MULTILINE)
    assert block, "docs/rig-toml.md has no ```toml example"
    path = tmp_path / "rig.toml"
    path.write_text(block.group(1), encoding="utf-8")
    config = load_config(path)
    assert config.source == str(path)
    assert config.cameras.views, "the example shows a [cameras.views.rXcY] table"
