"""Issue 15, section 4: each traceback or unclear error a new user hit, reproduced through the `rig` command (in this
process, through typer's CliRunner) and now one clear line and exit 1."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from rigctl.main import app

RIG = """
[rig]
name = "errors"
rows = 2
cols = 2
[cameras]
width = 96
height = 72
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A temporary data root on a 2x2 sim rig with three subjects, a background and a model; RIG_* pointing at it."""
    root = tmp_path_factory.mktemp("errors")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for key in ("RIG_DATA", "RIG_CONFIG", "RIG_DAEMON", "RIG_DAEMON_TOKEN"):
            patch.delenv(key, raising=False)
        (root / "rig.toml").write_text(RIG)
        patch.setenv("RIG_CONFIG", str(root / "rig.toml"))
        patch.setenv("RIG_DATA", str(root / "data"))
        patch.setenv("RIG_DAEMON", "off")
        for subject in (1, 2, 3):
            ok(rig("capture", "--subject", str(subject)))
        ok(rig("capture", "--background"))
        ok(
            rig(
                "model", "build", "--subjects", "1-3", "--size", "32x24", "--out", str(root / "model"), "--workers", "0"
            )
        )
        yield root


def rig(*args: str) -> object:
    return CliRunner().invoke(app, [*args, "--json"])


def ok(result: object) -> dict:
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout.strip().splitlines()[-1])


def refused(result: object, *phrases: str) -> str:
    """The one error line of a refused run: exit 1, no traceback, the --json result ok: false, every phrase in it."""
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.stderr
    payload = json.loads(result.stdout.strip().splitlines()[-1])
    assert payload["ok"] is False
    for phrase in phrases:
        assert phrase in errors[0], errors[0]
    return errors[0]


def test_a_sweep_beyond_a_hundred_turns_is_refused(world: Path) -> None:
    refused(rig("capture", "--subject", "1", "--sweep", "-1e308:1e308:1e305"), "--sweep", "beyond ±36000")


def test_subject_10000_gets_the_daemons_message_in_process_and_before_any_daemon(
    world: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """In-process 10000 used to write a 5-digit folder; the daemon refused it. Now both say the same thing, and the
    client refuses it before it asks any daemon (one configured at an address where none listens)."""
    from pydantic import ValidationError

    from capture.daemon.specs import parse_request
    from rig.errors import ConfigError
    from rig.values import check_subject

    with pytest.raises(ConfigError) as expected:
        check_subject(10000, "subject")
    message = str(expected.value)  # "subject 10000: a subject number is 1..9999 ..."
    assert "1..9999" in message
    in_process = refused(rig("capture", "--subject", "10000"))
    assert in_process == f"error: --{message}"
    monkeypatch.setenv("RIG_DAEMON", "http://127.0.0.1:9")
    through_client = refused(rig("capture", "--subject", "10000"))
    assert through_client == in_process
    with pytest.raises(ValidationError) as raised:
        parse_request({"kind": "capture", "subject": 10000})
    assert message in str(raised.value)
    assert not (world / "data" / "subjects" / "10000").exists()


def test_calibrate_solve_of_a_missing_directory_says_so(world: Path) -> None:
    refused(rig("calibrate", "solve", "/nonexistent"), "/nonexistent", "no such calibration capture directory")


def test_model_build_of_three_million_subjects_is_refused_at_once(world: Path) -> None:
    started = time.perf_counter()
    refused(rig("model", "build", "--subjects", "1-3000000"), "--subjects 3000000", "1..9999")
    assert time.perf_counter() - started < 5  # refused before the range is expanded (it used to run on)


def test_match_into_an_existing_file_is_refused(world: Path, tmp_path: Path) -> None:
    image = next((world / "data" / "subjects" / "0001").glob("captures/*/frames/000/r0c0.png"))
    occupied = tmp_path / "a-file"
    occupied.write_text("keep me")
    refused(
        rig("match", str(image), "--model", str(world / "model"), "--out", str(occupied)),
        str(occupied),
        "not a directory",
    )
    assert occupied.read_text() == "keep me"


@pytest.mark.parametrize("size", [(1, 1), (4, 3), (7, 5)])
def test_a_tiny_image_is_refused_not_matched_with_confidence(world: Path, tmp_path: Path, size: tuple) -> None:
    """The model's views are 32x24: an input upsampled more than 4x carries nothing to match (a 1x1 image used to be
    'matched'), so it is refused with the size it needs."""
    image = tmp_path / "tiny.png"
    cv2.imwrite(str(image), np.full((size[1], size[0], 3), 128, np.uint8))
    refused(
        rig("match", str(image), "--model", str(world / "model"), "--out", str(tmp_path / "out")),
        f"{size[0]}x{size[1]} px",
        "at least 8x6 px",
    )
    assert not (tmp_path / "out").exists()


def test_an_image_at_a_quarter_of_the_model_size_is_matched(world: Path, tmp_path: Path) -> None:
    source = next((world / "data" / "subjects" / "0002").glob("captures/*/frames/000/r0c1.png"))
    image = tmp_path / "small.png"
    cv2.imwrite(str(image), cv2.resize(cv2.imread(str(source)), (8, 6), interpolation=cv2.INTER_AREA))
    result = ok(rig("match", str(image), "--model", str(world / "model"), "--out", str(tmp_path / "out")))
    assert result["ok"] is True and (tmp_path / "out" / "match.json").is_file()


@pytest.mark.parametrize(
    ("manifest", "phrase"),
    [
        ([], "it holds a JSON array, not an object"),
        (None, "it holds a JSON null, not an object"),
        ({"framesets": 5}, "'framesets' is a JSON number, not a list"),
        ({"framesets": [None]}, "framesets[0] is a JSON null, not an object"),
    ],
)
def test_captures_show_verify_of_a_manifest_that_is_not_one(
    world: Path, tmp_path: Path, manifest: object, phrase: str
) -> None:
    capture = tmp_path / "capture"
    capture.mkdir()
    (capture / "manifest.json").write_text(json.dumps(manifest))
    refused(rig("captures", "show", str(capture), "--verify"), "is not a capture manifest", phrase, "recover")


def test_captures_show_verify_names_a_frame_without_sha256(world: Path, tmp_path: Path) -> None:
    import shutil

    original = next((world / "data" / "subjects" / "0003").glob("captures/*"))
    capture = tmp_path / original.name
    shutil.copytree(original, capture)
    manifest = json.loads((capture / "manifest.json").read_text())
    del manifest["framesets"][0]["views"]["r0c1"]["sha256"]
    manifest["framesets"][0]["views"]["r1c0"]["path"] = "../../outside.png"
    (capture / "manifest.json").write_text(json.dumps(manifest))
    result = rig("captures", "show", str(capture), "--verify")
    refused(result, "fail verification")
    problems = json.loads(result.stdout.strip().splitlines()[0])["problems"]
    assert "frameset 0 r0c1 (frames/000/r0c1.png): no sha256 in the manifest, cannot be verified" in problems
    assert "../../outside.png: outside the capture directory (not read)" in problems


def test_morph_reads_the_correspondence_file_before_loading_the_lumigraphs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A malformed correspondence file is refused before either lumigraph is opened (that took ~108 s)."""
    import pipeline.morph
    from pipeline.lumigraph_jobs import morph_paths
    from pipeline.morph import MorphSettings
    from rig.errors import ConfigError

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("a lumigraph was opened before the correspondence file was read")

    monkeypatch.setattr(pipeline.morph, "open_lumigraph", never)
    for name in ("source", "target"):
        (tmp_path / name).mkdir()
    spec = tmp_path / "pairs.json"
    spec.write_text(json.dumps({"version": 1, "units": "furlongs", "pairs": []}))
    with pytest.raises(ConfigError, match="'units' must be one of"):
        morph_paths(tmp_path / "source", tmp_path / "target", str(spec), tmp_path / "out", MorphSettings())
    spec.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        morph_paths(tmp_path / "source", tmp_path / "target", str(spec), tmp_path / "out", MorphSettings())


@pytest.mark.parametrize(
    ("option", "value", "phrase"),
    [
        ("--stages", "99999999999999999999", "2..1000 stages"),
        ("--stages", "1", "2..1000 stages"),
        ("--poisson-depth", "40", "1..14"),
        ("--max-pairs", "0", "3..100000"),
        ("--scale", "nan", "(0, 1]"),
    ],
)
def test_morph_values_are_checked_before_any_work(world: Path, option: str, value: str, phrase: str) -> None:
    refused(
        rig("morph", str(world), str(world), "--correspondences", "auto", "--out", str(world / "m"), option, value),
        phrase,
    )


def test_a_path_the_system_refuses_is_one_line(world: Path) -> None:
    refused(rig("morph", str(world), str(world), "--correspondences", "x" * 4096, "--out", str(world / "m")))
    refused(rig("lumigraph", "import", "x" * 4096, "--out", str(world / "l")), "File name too long")


def test_a_scheduler_that_is_not_an_address_is_refused(world: Path, tmp_path: Path) -> None:
    refused(
        rig(
            "model", "build", "--subjects", "1-3", "--size", "32x24", "--out", str(tmp_path / "m"), "--scheduler", "💥"
        ),
        "is not a dask scheduler address",
    )


@pytest.mark.parametrize(
    ("address", "phrase"),
    [
        ("0:360:0", "is not a dask scheduler address"),  # distributed itself ended in a bare AssertionError after 10 s
        ("tcp://127.0.0.1:1", "Connection refused"),  # distributed retried the refused port for its whole 10 s
        ("tcp://127.0.0.1:0", "port in 1-65535"),
        ("ucx://127.0.0.1:8786", "is not supported here"),
    ],
)
def test_a_scheduler_that_cannot_be_used_is_refused_at_once(world: Path, tmp_path: Path, address: str, phrase: str):
    started = time.monotonic()
    out = tmp_path / "m"
    refused(
        rig("model", "build", "--subjects", "1-3", "--size", "32x24", "--out", str(out), "--scheduler", address),
        phrase,
    )
    assert time.monotonic() - started < 8  # not the 10 s connect timeout distributed waited out
    assert not out.exists()


def test_videos_have_bounded_frames(world: Path, tmp_path: Path) -> None:
    refused(
        rig(
            "render", "traversal", "--model", str(world / "model"), "--out", str(tmp_path / "t"), "--frames", "1000000"
        ),
        "1..100000 frames",
    )


def test_lumigraph_build_takes_a_capture_or_photos_and_names_what_is_wrong(world: Path, tmp_path: Path) -> None:
    refused(rig("lumigraph", "build", "--out", str(tmp_path / "a")), "a capture directory or --photos")
    both = rig("lumigraph", "build", str(tmp_path), "--photos", str(tmp_path), "--out", str(tmp_path / "b"))
    refused(both, "one of them")
    refused(rig("lumigraph", "build", "--photos", str(tmp_path)), "--out DIR is required")
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "a.png"), np.full((64, 64, 3), 128, np.uint8))
    refused(rig("lumigraph", "build", "--photos", str(one), "--out", str(tmp_path / "c")), "photo")
    assert not (tmp_path / "c").exists()
