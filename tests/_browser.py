"""The distribution's headless Chromium for the live view's browser tests (one place for both files).

Outside CI a missing Chromium, ChromeDriver, selenium or bokeh skips the test; in CI (``CI`` set)
it fails: CI must run them (.ci/run installs the distribution's packages).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def require_browser() -> None:
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    for mod in ("selenium", "bokeh"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(f"python package {mod}")
    if missing:
        what = ", ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser tests, but these are missing: {what}")
        pytest.skip(f"no browser here: {what} missing")


@contextmanager
def headless_chromium(profile_dir: Path) -> Iterator[object]:
    """A selenium driver of headless Chromium with a fresh profile, its console log kept."""
    require_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_OFFLINE", "true")  # selenium must not look for drivers on the network
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    # no background networking: this machine has no network but loopback
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", f"--user-data-dir={profile_dir}", "--window-size=1400,1000"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    # generous: on a loaded 2-core machine the page's first load takes tens of seconds
    driver.set_page_load_timeout(300)
    driver.set_script_timeout(120)
    try:
        yield driver
    finally:
        driver.quit()
