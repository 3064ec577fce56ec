"""The vendored real recordings (tests/data) are complete and unchanged: every file listed in SHA256SUMS has its
recorded sha256, and every file there (other than the README and the list itself) is listed."""

from __future__ import annotations

import hashlib

from tests.conftest import TEST_DATA

SUMS = TEST_DATA / "SHA256SUMS"
UNLISTED = {"README.md", "SHA256SUMS"}


def _recorded() -> dict[str, str]:
    """Relative path -> sha256 hex, from `sha256sum` output ("<hex>  <path>" per line)."""
    recorded = {}
    for number, line in enumerate(SUMS.read_text().splitlines(), 1):
        digest, _, path = line.partition("  ")
        assert len(digest) == 64 and path, f"{SUMS}:{number}: not a sha256sum line: {line!r}"
        recorded[path] = digest
    return recorded


def _sha256(path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def test_every_vendored_file_has_its_recorded_checksum() -> None:
    recorded = _recorded()
    assert len(recorded) >= 26  # 9 caliscope files, 17 cube files
    wrong = {path: digest for path, digest in recorded.items() if _sha256(TEST_DATA / path) != digest}
    assert not wrong, f"changed or truncated (recorded sha256 differs): {sorted(wrong)}"


def test_every_file_in_the_data_folder_is_listed() -> None:
    present = {
        path.relative_to(TEST_DATA).as_posix()
        for path in TEST_DATA.rglob("*")
        if path.is_file() and path.name not in UNLISTED and "__pycache__" not in path.parts
    }
    assert present == set(_recorded()), f"unlisted: {sorted(present - set(_recorded()))}"


def test_each_recording_carries_its_licence() -> None:
    for name in ("caliscope-4cam-charuco", "lumigraph-cube"):
        assert (TEST_DATA / name / "LICENSE").is_file(), name
        assert f"{name}/LICENSE" in _recorded()
