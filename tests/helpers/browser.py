"""A real browser for the web pages' tests: Debian's chromium driven through its
chromium-driver by Selenium, headless, with a fresh profile and nothing that reaches the
network (the machine's network is closed); and ``magbench web``'s app served by uvicorn on
a free loopback port in a thread.  Without the binaries the tests skip, unless
MAGBENCH_REQUIRE_BROWSER=1 (CI sets it when they are installed)."""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM, DRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1280,900")


def browser_or_skip() -> None:
    if CHROMIUM.is_file() and DRIVER.is_file():
        return
    if os.environ.get("MAGBENCH_REQUIRE_BROWSER") == "1":
        pytest.fail(f"MAGBENCH_REQUIRE_BROWSER=1 but {CHROMIUM} or {DRIVER} is missing")
    pytest.skip("no chromium and chromium-driver (apt-get install chromium chromium-driver)")


@contextlib.contextmanager
def chromium() -> Iterator[Any]:
    """A headless chromium through Selenium (console messages kept for ``console``)."""
    browser_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_AVOID_STATS", "true")  # Selenium Manager: no telemetry
    with tempfile.TemporaryDirectory(prefix="mbchrome") as profile:
        options = webdriver.ChromeOptions()
        options.binary_location = str(CHROMIUM)
        for flag in (*FLAGS, f"--user-data-dir={profile}"):
            options.add_argument(flag)
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        driver = webdriver.Chrome(options=options, service=Service(str(DRIVER)))
        try:
            yield driver
        finally:
            driver.quit()


def console_errors(driver: Any) -> list[str]:
    """The console's errors since the last call (a CSP violation is one)."""
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


@contextlib.contextmanager
def served(app: Any) -> Iterator[str]:
    """The app on a free loopback port in a thread; its base URL."""
    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
