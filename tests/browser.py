"""Headless Chromium for the dashboard's tests: Debian's chromium and chromedriver (which
`make install` installs), driven by Selenium, with nothing reaching the network."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
# Chromium's own connections (updates, sync, lookups) would be refused on a closed network.
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@contextlib.contextmanager
def chromium(width: int = 1400, height: int = 1000) -> Iterator[Any]:
    """A Selenium driver of a headless Chromium with an empty profile of its own."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    assert CHROMIUM.exists() and CHROMEDRIVER.exists(), (
        "the browser tests need Debian's chromium and chromium-driver; `make install` "
        "installs them (as root), or `apt-get install chromium chromium-driver`"
    )
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    profile = tempfile.mkdtemp(prefix="mddpg-chromium-")
    for flag in [*FLAGS, f"--window-size={width},{height}", f"--user-data-dir={profile}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    try:
        yield driver
    finally:
        driver.quit()


@contextlib.contextmanager
def dashboard(*args: str, refresh: float = 0.5) -> Iterator[str]:
    """`mddpg dashboard ARGS` on a free loopback port, in a process of its own; yields its
    address once it listens (it prints the address after binding the port)."""
    command = [sys.executable, "-m", "mddpg_cli.cli", "dashboard", "--port", "0"]
    process = subprocess.Popen(
        [*command, "--refresh", str(refresh), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert process.stdout is not None
        line = process.stdout.readline()  # blocks until it listens, or ends
        found = re.search(r"http://\S+/", line)
        if found is None:
            process.wait()
            raise AssertionError(f"the dashboard did not start: {line}{process.stderr.read()}")  # type: ignore[union-attr]
        yield found.group(0).rstrip("/")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        process.wait()
