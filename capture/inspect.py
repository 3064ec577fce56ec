"""What `rig captures show` reports of one capture: its manifest summary, and with `verify` the files that fail
their manifest's hashes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from capture.store import read_manifest, verify_capture

SUMMARY_KEYS = ("capture_id", "subject", "kind", "backend", "status", "complete", "created", "finished", "error")


def describe_capture(directory: Path, verify: bool = False) -> dict[str, Any]:
    """The summary of the capture in `directory`: capture_dir, the manifest's SUMMARY_KEYS, the number of
    framesets, the views, the scene; with `verify`, `problems`: every file that is missing or fails its sha256."""
    manifest = read_manifest(directory)
    framesets = manifest.get("framesets", [])
    summary = {
        "capture_dir": str(directory),
        **{key: manifest.get(key) for key in SUMMARY_KEYS},
        "framesets": len(framesets),
        "views": sorted({view for frameset in framesets for view in frameset.get("views", {})}),
        "scene": (manifest.get("scene") or {}).get("name"),
    }
    if verify:
        summary["problems"] = verify_capture(directory)
    return summary
