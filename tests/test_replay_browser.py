"""The replay page in a real headless browser: it draws the line and its clock and parts counter
advance. Chromium and its driver come from the system's packages (``apt-get install chromium
chromium-driver``; ``.ci/run`` installs them), selenium from the ``dev`` extra."""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.run import load_run_config
from gantry_sb3.sim import HeuristicController, make_line
from gantry_sb3.sim.trace import TraceReader, record_episode

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")

webdriver = pytest.importorskip(
    "selenium.webdriver", reason="selenium is not installed (pip install -e '.[dev]')"
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="no headless browser: apt-get install chromium chromium-driver",
)


def seconds(clock: str) -> float:
    h, m, s = clock.split(":")
    return int(h) * 3600 + int(m) * 60 + float(s)


@pytest.fixture
def browser(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    monkeypatch.setenv("SE_AVOID_STATS", "true")  # the driver is given: nothing to look up
    options = Options()
    options.binary_location = CHROMIUM
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1300,720",
    ):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # to see script errors
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def test_replay_page_draws_the_line_and_advances(browser, tmp_path: Path) -> None:
    from PIL import Image
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    trace = tmp_path / "t.jsonl"
    preset = "exp2-restricted"
    record_episode(
        make_line(load_run_config(preset).line, 0), HeuristicController(), 1800.0, trace, 0,
        policy="heuristic", source=preset,
    )  # fmt: skip
    page = tmp_path / "replay.html"
    res = CliRunner().invoke(app, ["replay", str(trace), "-o", str(page)])
    assert res.exit_code == 0, res.stderr
    header = TraceReader(trace).header

    browser.get(page.as_uri() + "#speed=120")
    wait = WebDriverWait(browser, 20)
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "g.station"))
    assert len(browser.find_elements(By.CSS_SELECTOR, "g.station")) == header.n_stations
    assert len(browser.find_elements(By.CSS_SELECTOR, "g.loader")) == header.n_loaders
    assert browser.find_element(By.ID, "title").text == f"heuristic on {preset}"

    clock = browser.find_element(By.ID, "clock")
    parts = browser.find_element(By.ID, "parts")
    t0 = seconds(clock.text)
    time.sleep(1.0)
    t1 = seconds(clock.text)
    assert t1 > t0, (t0, t1)  # the clock runs
    # At 120x, the first parts reach Conveyor_Out within a few seconds of playback.
    wait.until(lambda d: int(parts.text) > 0)
    positions = {browser.find_element(By.ID, "loader-0").get_attribute("transform")}
    for _ in range(10):
        time.sleep(0.2)
        positions.add(browser.find_element(By.ID, "loader-0").get_attribute("transform"))
    assert len(positions) > 1  # loader 1 moves along the track
    states = {
        el.get_attribute("data-state")
        for el in browser.find_elements(By.CSS_SELECTOR, "g.station rect[data-state]")
    }
    assert states & {"processing", "finished"}  # machines are coloured by their state

    shot = tmp_path / "replay.png"
    assert browser.save_screenshot(str(shot))
    image = Image.open(shot).convert("RGB")
    assert image.width >= 1000 and image.height >= 500
    # The line is drawn: the loaders' colours and the track's grey are on the screenshot.
    colours = {rgb for _, rgb in image.getcolors(maxcolors=1 << 20)}
    for wanted in ((0x4C, 0x78, 0xA8), (0xF5, 0x85, 0x18), (0x55, 0x55, 0x55)):
        assert any(all(abs(a - b) <= 6 for a, b in zip(c, wanted, strict=True)) for c in colours), (
            wanted
        )
    assert re.fullmatch(r"\d+:\d\d:\d\d\.\d", clock.text)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []  # the script ran without an error
