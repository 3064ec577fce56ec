"""Shared fixtures: small simulated rigs (fast) and temporary data roots."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from rig.config import RigConfig

# The real recordings the tests read, vendored with their licences and checksums (tests/data/README.md, SHA256SUMS).
TEST_DATA = Path(__file__).resolve().parent / "data"
# The folder whose data/ holds them, for paths written SHARED / "data" / NAME (the lab's common folder before).
SHARED = TEST_DATA.parent


def small_config(
    rows: int = 2, cols: int = 3, width: int = 160, height: int = 120, sim: dict | None = None
) -> RigConfig:
    """A small sim rig: few cameras at low resolution, same optics as the default (wider spacing keeps the baseline).
    `sim` overrides keys of the [sim] section."""
    return RigConfig().with_updates(
        rig={"rows": rows, "cols": cols, "name": "test-rig"},
        cameras={"width": width, "height": height},
        sim={"column_spacing_m": 0.12, "row_spacing_m": 0.12, **(sim or {})},
    )


@pytest.fixture
def config() -> RigConfig:
    return small_config()


@pytest.fixture
def data_root(tmp_path: Path) -> Path:
    return tmp_path / "rig-data"


@pytest.fixture
def shared() -> Path:
    """The folder whose data/ holds the vendored real recordings (tests/data): always present, never skipped."""
    return SHARED


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, str]:
    """Environment for CLI subprocesses: no RIG_* settings leak in, a temp working directory."""
    for key in list(os.environ):
        if key.startswith("RIG_"):
            monkeypatch.delenv(key)
    monkeypatch.chdir(tmp_path)
    return dict(os.environ)


def pytest_configure(config: pytest.Config) -> None:
    # A shell that starts the suite in the background (`cmd &` without job control) leaves SIGINT ignored, and an
    # ignored signal stays ignored across exec: the Ctrl-C tests' `rig` children then never see theirs (3 tests
    # failed in a fresh clone run as `bash -c '... bash .ci/run' &`). Handled here instead, so that every child
    # starts with the default action, as a command typed at a terminal does.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked `hardware` need the real rig: skipped unless RIG_HARDWARE=1 (DESIGN.md)."""
    if os.environ.get("RIG_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs the real rig hardware; run with RIG_HARDWARE=1")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
