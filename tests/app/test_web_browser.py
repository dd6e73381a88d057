"""``magbench web`` in a real browser (headless chromium): each page of a demo lab opens
without a console error (a CSP violation is one), a run leads to its certificate and back,
the runs filter, the approval queue reads.  Screenshots of each page go to
MAGBENCH_SCREENSHOTS (a folder) when it is set."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
from helpers.browser import chromium, console_errors, served
from helpers.web_lab import lab, web_lab  # noqa: F401 (the module's fixtures)

from bench.app.web.app import create_app
from bench.app.web.source import JournalSource

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def site(web_lab: dict[str, Any]):  # noqa: F811
    source = JournalSource(web_lab["store"], web_lab["keys"])
    with served(create_app(source)) as url, chromium() as driver:
        yield {"url": url, "driver": driver, **web_lab}
    source.close()


def _open(site: dict[str, Any], path: str, name: str, status: int = 200) -> Any:
    """Open ``path``; no console error but, for an error page, its own status."""
    driver = site["driver"]
    driver.get(site["url"] + path)
    _shot(site, name)
    own = f"{site['url']}{path} - Failed to load resource: the server responded with a " \
          f"status of {status}"
    assert [e for e in console_errors(driver) if not e.startswith(own)] == [], path
    return driver


@pytest.mark.parametrize(("path", "name", "heading"), [
    ("/", "index", "The lab's record"), ("/runs", "runs", "Runs"),
    ("/certificates", "certificates", "Certificates"),
    ("/approvals", "approvals", "Approval queue"), ("/nightly", "nightly", "Nightly"),
    ("/benches", "benches", "Benches"),
])
def test_each_page_opens_clean(site: dict[str, Any], path: str, name: str,
                               heading: str) -> None:
    from selenium.webdriver.common.by import By

    driver = _open(site, path, name)
    assert driver.find_element(By.TAG_NAME, "h1").text.startswith(heading)


@pytest.mark.parametrize(("path", "name", "status", "heading"), [
    ("/runs/R-20000101-0001", "not-found", 404, "Not found"),
    ("/runs?procedure=%3Cscript%3Ealert(1)%3C/script%3E", "bad-request", 400, "Bad request"),
])
def test_an_error_page_is_a_page(site: dict[str, Any], path: str, name: str, status: int,
                                 heading: str) -> None:
    from selenium.webdriver.common.by import By

    driver = _open(site, path, name, status)
    assert driver.find_element(By.TAG_NAME, "h1").text.startswith(heading)
    assert driver.find_elements(By.TAG_NAME, "script")[0].get_attribute("src").endswith(
        "/static/web.js")  # the script in the query string is text, not an element
    assert driver.find_element(By.TAG_NAME, "h1").text.startswith(heading)


def test_a_run_to_its_certificate_and_back(site: dict[str, Any]) -> None:
    from selenium.webdriver.common.by import By

    uid = site["runs"]["as_left"]
    driver = _open(site, "/runs", "runs-list")
    driver.find_element(By.LINK_TEXT, uid).click()
    assert driver.find_element(By.TAG_NAME, "h1").text.startswith(f"Run {uid}")
    assert "sealed by" in driver.find_element(By.ID, "integrity").text
    _shot(site, "run")
    frame = driver.find_element(By.CSS_SELECTOR, "iframe.report")
    driver.execute_script("arguments[0].scrollIntoView()", frame)
    _shot(site, "run-report")
    driver.switch_to.frame(frame)
    assert uid in driver.find_element(By.TAG_NAME, "h1").text  # the report, in its frame
    driver.switch_to.default_content()
    driver.find_element(By.LINK_TEXT, site["approved"]).click()
    assert site["approved"] in driver.find_element(By.TAG_NAME, "h1").text
    checks = driver.find_element(By.ID, "checks").text
    assert "FAIL" not in checks and "approved by Dr Ada Lane" in checks
    _shot(site, "certificate")
    driver.find_element(By.ID, "run-link").click()
    assert driver.find_element(By.TAG_NAME, "h1").text.startswith(f"Run {uid}")
    assert console_errors(driver) == []


def test_filter_the_runs(site: dict[str, Any]) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    driver = _open(site, "/runs", "runs-before-filter")
    Select(driver.find_element(By.NAME, "procedure")).select_by_visible_text("multi-position")
    driver.find_element(By.CSS_SELECTOR, "form.filters button").click()
    assert "procedure=multi-position" in driver.current_url
    rows = driver.find_elements(By.CSS_SELECTOR, "table.list tbody tr")
    assert len(rows) == 1 and site["runs"]["calibration"] in rows[0].text
    _shot(site, "runs-filtered")
    assert console_errors(driver) == []


def test_read_the_approval_queue(site: dict[str, Any]) -> None:
    from selenium.webdriver.common.by import By

    driver = _open(site, "/approvals", "approvals-queue")
    drafts = driver.find_elements(By.CSS_SELECTOR, "section.draft")
    assert len(drafts) == 1 and site["draft"] in drafts[0].text
    assert f"magbench certificate approve {site['draft']}" in drafts[0].text


def _shot(site: dict[str, Any], name: str) -> None:
    folder = os.environ.get("MAGBENCH_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        site["driver"].save_screenshot(str(Path(folder) / f"{name}.png"))
