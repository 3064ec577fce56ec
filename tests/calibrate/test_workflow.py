"""calibrate.workflow: a calibration directory appears whole or not at all, and bad inputs are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from calibrate.workflow import CalibrationInputs, write_calibration
from rig.errors import ConfigError

DOCUMENT = {
    "cameras": {
        "r0c0": {
            "image_size": [64, 48],
            "K": [[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]],
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
            "R_cam_rig": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]],
            "t_cam_rig": [0.0, 0.0, 0.0],
        }
    },
    "rms_px": 0.2,
}


def test_a_failed_write_leaves_nothing_that_looks_like_a_calibration(tmp_path: Path, monkeypatch) -> None:
    import calibrate.report

    def broken_report(result: object, directory: Path, document: dict | None = None) -> Path:
        (directory / "report.html").write_text("<html>half")
        raise RuntimeError("the report's plot failed")

    monkeypatch.setattr(calibrate.report, "write_report", broken_report)
    target = tmp_path / "calibrations" / "20261220T000000-abcdef"
    with pytest.raises(RuntimeError, match="plot failed"):
        write_calibration(DOCUMENT, object(), target)
    assert not target.exists()
    assert list((tmp_path / "calibrations").iterdir()) == []  # no hidden partial either


def test_a_calibration_is_never_written_over(tmp_path: Path) -> None:
    target = tmp_path / "out"
    target.mkdir()
    (target / "calibration.json").write_text("{}")
    with pytest.raises(ConfigError, match="never overwritten"):
        write_calibration(DOCUMENT, object(), target)
    assert (target / "calibration.json").read_text() == "{}"


def test_inputs_name_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such calibration capture directory"):
        CalibrationInputs((tmp_path / "nope",)).check()
    with pytest.raises(ConfigError, match="not a capture"):
        CalibrationInputs((tmp_path,)).check()
    with pytest.raises(ConfigError, match="one of them"):
        CalibrationInputs((tmp_path,), images=tmp_path).check()
    with pytest.raises(ConfigError, match="at least one"):
        CalibrationInputs().check()
