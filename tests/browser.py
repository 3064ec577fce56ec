"""Headless Chromium for the tests that need a real browser: Debian's /usr/bin/chromium driven by playwright (never
`playwright install`: it downloads). `.ci/run` installs chromium when it can; without it the tests skip, saying so."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(), reason=f"{CHROMIUM} is absent: install Debian's chromium (apt-get install chromium)"
)


@contextlib.contextmanager
def chromium_page(**page_options: Any) -> Iterator[Any]:
    """A new page of a headless Chromium, closed afterwards (skips the test without playwright)."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            yield browser.new_page(**page_options)
        finally:
            browser.close()
