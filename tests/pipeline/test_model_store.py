"""The model build takes persons only: an object captured under a person's subject number is skipped, and named."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from capture.store import CaptureStore
from pipeline.model_store import latest_captures
from rig.errors import ConfigError
from rigctl.commands.capture import run_capture

RIG = """
[rig]
name = "persons-only"
rows = 2
cols = 2
[cameras]
width = 96
height = 72
"""


def test_object_captures_are_not_taken_as_persons(tmp_path: Path, monkeypatch, caplog) -> None:
    monkeypatch.setenv("RIG_DAEMON", "off")
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG)
    root = tmp_path / "data"
    person = run_capture(3, root, rig, None, "person", None)
    torus = run_capture(3, root, rig, None, "torus", None)  # newer than the person, same subject number
    only_torus = run_capture(4, root, rig, None, "torus", None)
    store = CaptureStore(root)
    try:
        with caplog.at_level(logging.WARNING, logger="pipeline.model_store"):
            (views,) = latest_captures(store, [3])
        assert Path(views.capture_dir) == Path(person["capture_dir"])
        assert torus["capture_id"] in caplog.text and "persons only" in caplog.text
        with pytest.raises(ConfigError, match="of a person for subject"):
            latest_captures(store, [4])
        assert only_torus["complete"]
    finally:
        store.close()
