"""The policy history in real headless Chromium: two versions uploaded with their tags through
the form, each evaluated, then the policies page and the history page (its chart drawn, the
versions in order, the strongest attack per ε), reached from the evaluation page's link; no
console errors, a screenshot per page (test-artifacts/ui/, as test_ui_browser.py)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from harvest_core.policies.bundle import bundle_bytes
from harvest_core.policies.network import init_bundle
from harvest_core.sim.scenario import PRESETS
from tests.service.live_server import Live
from tests.service.test_ui_browser import _by, _check_page, _sign_in, _status, _submit, browser, live

__all__ = ["browser", "live"]  # the fixtures, shared with the dashboard's own browser test

pytestmark = pytest.mark.browser


def _upload_and_evaluate(driver: Any, live: Live, policy: Path, version: str) -> str:
    find = driver.find_element
    driver.get(f"{live.url}/ui/new")
    find(_by("ID"), "file").send_keys(str(policy))
    find(_by("ID"), "policy_name").send_keys("moving")
    find(_by("ID"), "policy_version").send_keys(version)
    _submit(driver, "upload")
    assert find(_by("ID"), "uploaded").is_displayed()
    assert f"moving {version}" in find(_by("CSS_SELECTOR"), "#policy option:checked").text
    for attack in ("uniform", "action-uniform"):
        find(_by("ID"), f"attack-{attack}").click()
    for field, value in (("epsilons", "0.05 0.1"), ("episodes", "3")):
        find(_by("ID"), field).clear()
        find(_by("ID"), field).send_keys(value)
    _submit(driver, "start")
    deadline = time.monotonic() + 120
    while (status := _status(driver)) != "succeeded":  # the page refreshes itself every 3 s
        assert status in ("queued", "running", None), status
        assert time.monotonic() < deadline, "the evaluation did not finish"
        time.sleep(0.5)
    return driver.current_url.rsplit("/", 1)[1]


def test_history_in_chromium(browser: Any, live: Live, tmp_path: Path) -> None:
    driver, find = browser, browser.find_element
    _sign_in(driver, live, live.token("alice"))
    jobs = []
    for seed, version in ((0, "1.10"), (1, "1.9")):  # uploaded out of order
        path = tmp_path / f"v{version}.safetensors"
        path.write_bytes(bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=seed)))
        jobs.append(_upload_and_evaluate(driver, live, path, version))
    assert "per-episode ECTs" in find(_by("ID"), "download-episodes").text
    assert len(driver.find_elements(_by("CSS_SELECTOR"), "#conditions a.episodes-csv")) == 5

    driver.get(f"{live.url}/ui/policies")
    assert [r.get_attribute("data-id") for r in driver.find_elements(_by("CSS_SELECTOR"), "#policies tbody tr")]
    _check_page(driver, "7-policies")

    driver.get(f"{live.url}/ui/evaluations/{jobs[0]}")
    _submit(driver, "history-link")
    assert "/ui/history/moving" in driver.current_url
    rows = driver.find_elements(_by("CSS_SELECTOR"), "#history tbody tr")
    assert [r.get_attribute("data-version") for r in rows] == ["1.9", "1.10"]
    svg = find(_by("CSS_SELECTOR"), "#chart-history-ect svg.chart")
    assert svg.size["width"] > 200 and svg.size["height"] > 200  # laid out, not empty
    # nominal and each (attack, ε): 1 + 2 x 2 lines, each attack in its colour on every page
    lines = driver.find_elements(_by("CSS_SELECTOR"), "#chart-history-ect polyline.line")
    assert len(lines) == 5
    colours = {line.get_attribute("stroke") for line in lines}
    assert len(colours) == 3
    swatches = {s.get_attribute("fill") for s in driver.find_elements(_by("CSS_SELECTOR"), "#history svg.swatch rect")}
    assert swatches and swatches <= colours  # the table's strongest attacks in the chart's colours
    _check_page(driver, "8-history")
