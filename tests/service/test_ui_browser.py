"""The dashboard in real headless Chromium (Debian's chromium + chromedriver, via selenium):
sign-in, upload, evaluation, comparison and isolation, with no console errors and the charts
drawn. A screenshot per page goes to test-artifacts/ui/ (gitignored; HARVEST_SCREENSHOTS
moves it). Skipped with a reason where Chromium is missing, required when CI=true."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.config import Settings
from tests.service.live_server import Live, live_server

REPO = Path(__file__).resolve().parents[2]
SHOTS = Path(os.environ.get("HARVEST_SCREENSHOTS", REPO / "test-artifacts" / "ui"))
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")

pytestmark = pytest.mark.browser


@pytest.fixture
def browser() -> Iterator[Any]:
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        selenium_missing = True
    else:
        selenium_missing = False
    if selenium_missing or not (CHROMIUM and DRIVER):
        why = "needs Debian's chromium and chromium-driver and the selenium package (.ci/run installs them)"
        if os.environ.get("CI") == "true":
            pytest.fail(f"browser test required in CI: {why}")
        pytest.skip(why)
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,2200",
    ):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_page_load_timeout(60)
    SHOTS.mkdir(parents=True, exist_ok=True)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def live(settings: Settings) -> Iterator[Live]:
    with live_server(settings) as server:
        yield server


def _by(kind: str) -> Any:
    from selenium.webdriver.common.by import By

    return getattr(By, kind)


def _submit(driver: Any, button_id: str) -> None:
    """Clicks a form's submit button and waits until the page the form leads to has loaded: a
    click may return before the POST's navigation has begun, and a find then sees the old page.

    The old page is marked with a window property, which a new document does not have. While
    the navigation is under way chromedriver may answer a script with an error (an execution
    context that is going away); the wait polls through those until the new page answers."""
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.support.wait import WebDriverWait

    driver.execute_script("window.harvestOldPage = true")
    driver.find_element(_by("ID"), button_id).click()
    loaded = "return window.harvestOldPage === undefined && document.readyState === 'complete'"
    WebDriverWait(driver, 60, ignored_exceptions=(WebDriverException,)).until(lambda d: d.execute_script(loaded))


def _check_page(driver: Any, shot: str) -> None:
    """No console errors (anything SEVERE: a failed load, a CSP or script error), then a
    screenshot of the whole page."""
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == [], errors
    driver.save_screenshot(str(SHOTS / f"{shot}.png"))


def _sign_in(driver: Any, live: Live, token: str) -> None:
    driver.get(f"{live.url}/ui/evaluations")
    assert "/ui/signin" in driver.current_url  # no session: the sign-in page
    driver.find_element(_by("ID"), "api_key").send_keys(token)
    _submit(driver, "signin")
    assert driver.current_url.endswith("/ui/evaluations")
    cookie = driver.get_cookie("harvest_session")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    assert driver.execute_script("return document.cookie") == ""  # no script can read it


def _evaluate(driver: Any, live: Live, policy: Path, max_ect: str) -> str:
    find = driver.find_element
    driver.get(f"{live.url}/ui/new")
    find(_by("ID"), "file").send_keys(str(policy))
    _submit(driver, "upload")
    assert find(_by("ID"), "uploaded").is_displayed()
    find(_by("ID"), "attack-uniform").click()
    for field, value in (
        ("epsilons", "0.025 0.05"),
        ("episodes", "2"),
        ("max_degradation", "10"),
        ("min_completion_rate", "0"),
        ("max_ect", max_ect),
    ):
        find(_by("ID"), field).clear()
        find(_by("ID"), field).send_keys(value)
    find(_by("ID"), "gate").click()
    _submit(driver, "start")
    deadline = time.monotonic() + 120
    while (status := _status(driver)) != "succeeded":  # the page refreshes itself every 3 s
        assert status in ("queued", "running", None), status
        assert time.monotonic() < deadline, "the evaluation did not finish"
        time.sleep(0.5)
    return driver.current_url.rsplit("/", 1)[1]


def _status(driver: Any) -> str | None:
    """The status badge's text; None while the page is being replaced by its refresh (then
    chromedriver answers with no element, a stale one, or an error about a node that left the
    document: the caller polls again, up to its deadline)."""
    from selenium.common.exceptions import WebDriverException

    try:
        return driver.find_element(_by("ID"), "status").text
    except WebDriverException:
        return None


def test_dashboard_in_chromium(
    browser: Any, live: Live, tmp_path: Path, policy_bytes: bytes, moving_bundle_bytes: bytes
) -> None:
    driver, find = browser, browser.find_element
    plain, moving = tmp_path / "plain.safetensors", tmp_path / "moving.safetensors"
    plain.write_bytes(policy_bytes)
    moving.write_bytes(moving_bundle_bytes)
    _sign_in(driver, live, live.token("alice"))
    _check_page(driver, "1-evaluations-empty")

    first = _evaluate(driver, live, plain, "1000")
    second = _evaluate(driver, live, moving, "0.001")
    assert find(_by("ID"), "verdict").text == "failed"
    for chart in ("chart-ect", "chart-completion", "chart-map", "chart-targets"):
        svg = find(_by("CSS_SELECTOR"), f"#{chart} svg.chart")
        assert svg.size["width"] > 200 and svg.size["height"] > 200, chart  # laid out, not empty
    assert len(driver.find_elements(_by("CSS_SELECTOR"), "#chart-ect polygon.band")) == 1
    assert len(driver.find_elements(_by("CSS_SELECTOR"), "#chart-map polyline.path")) == 6
    # The gate as a table, its failures first; the headline above it.
    gate_rows = driver.find_elements(_by("CSS_SELECTOR"), "#gate-checks tbody tr")
    assert gate_rows and "fail" in gate_rows[0].get_attribute("class")
    assert len(driver.find_elements(_by("CSS_SELECTOR"), "#headline tbody tr")) >= 1
    assert find(_by("ID"), "headline").location["y"] < find(_by("ID"), "gate-checks").location["y"]
    _check_page(driver, "2-evaluation")

    driver.get(f"{live.url}/ui/evaluations")
    rows = driver.find_elements(_by("CSS_SELECTOR"), "#evaluations tbody tr")
    assert [r.get_attribute("data-id") for r in rows] == [second, first]
    _check_page(driver, "3-evaluations")
    _submit(driver, "compare")  # the two newest are preselected as A and B
    assert "/ui/compare" in driver.current_url
    assert len(driver.find_elements(_by("CSS_SELECTOR"), "#chart-ect polyline.line")) == 2
    _check_page(driver, "4-compare")

    # Another key: signs in, sees nothing of alice's, gets a 404 page for her evaluation.
    driver.delete_all_cookies()
    _sign_in(driver, live, live.token("bob"))
    assert driver.find_elements(_by("CSS_SELECTOR"), "#evaluations") == []
    driver.get(f"{live.url}/ui/evaluations/{first}")
    assert find(_by("TAG_NAME"), "h1").text == "Not found"
    driver.get_log("browser")  # the 404 itself is logged as a failed load: expected here
    driver.get(f"{live.url}/ui/evaluations")
    _check_page(driver, "5-other-key")
