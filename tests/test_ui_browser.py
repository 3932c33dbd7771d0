"""The browser page in a real headless browser: Debian's chromium driven by Selenium.

The service runs as deployed (``python -m service`` on loopback, ``API_KEY`` set) with
fixed, seeded, untrained rotate-x/y/z checkpoints (``service.testing.write_models``), so a
z-y-z goal can be chained at all (only rotate-z ships today; with the shipped models the
page would show the 422 instead). The browser opens the page without a key, sees the 401,
enters the key, triggers a 422 on the seed and sees the field named, then runs a z-y-z goal
and waits for the plan table, the episode table and the decoded GIF.

Skipped, with the reason, where chromium, chromedriver or selenium is missing; ``.ci/run``
installs the first two and ``pip install -e '.[dev]'`` the third, so CI runs it.
``UI_SCREENSHOT=docs/ui.png`` also writes the README's screenshot (palette PNG).
"""

from __future__ import annotations

import base64
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.testing import RunningServer, serve, write_models
from trainer.evaluation.held_out import record_evaluation
from trainer.policy import read_manifest

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
if CHROMIUM is None or CHROMEDRIVER is None:
    pytest.skip("needs Debian's chromium and chromium-driver on PATH "
                "(apt-get install chromium chromium-driver; .ci/run does)",
                allow_module_level=True)
webdriver = pytest.importorskip("selenium.webdriver",
                                reason="selenium (a dev dependency: pip install -e '.[dev]')")
from selenium.common.exceptions import StaleElementReferenceException  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402

# make test-fast leaves this module out: drives a real browser against a real server (~20 s)
pytestmark = pytest.mark.slow

KEY = "browser-test-key-0123456789"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-proxy-server", "--window-size=1280,900")
WAIT_S = 90
# Records every progress text shown: a fast episode may show and hide it between two polls.
SEE_PROGRESS = """
window.progressSeen = [];
const box = document.getElementById('progress-box');
new MutationObserver(() => {
  if (!box.hidden) window.progressSeen.push(document.getElementById('progress-text').textContent);
}).observe(box, {attributes: true, childList: true, characterData: true, subtree: true});
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningServer]:
    models = write_models(tmp_path_factory.mktemp("ui-models"), end_to_end=False)
    sha = read_manifest(models / "rotate-x")["sha256"]  # one measured success for the table
    record_evaluation(models / "rotate-x", {"task": "rotate-x", "success_rate": 0.25,
                                            "episodes": 4, "sha256": sha})
    env = {"MODELS_DIR": str(models), "API_KEY": KEY, "POOL_THREADS": "1",
           "LOG_LEVEL": "warning"}
    with serve(env) as srv:
        yield srv


@pytest.fixture()
def browser(tmp_path: Path) -> Iterator[Any]:
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM  # type: ignore[assignment]
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path / 'profile'}")  # fresh, nothing remembered
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # An explicit driver path: Selenium Manager never runs, so nothing is downloaded.
    service = Service(executable_path=CHROMEDRIVER, log_output=str(tmp_path / "driver.log"))
    driver = webdriver.Chrome(service=service, options=options)
    try:
        yield driver
    finally:
        driver.quit()


def text(driver: Any, css: str) -> str:
    return str(driver.find_element(By.CSS_SELECTOR, css).text)


def rows(driver: Any, table: str) -> list[list[str]]:
    return [[td.text for td in tr.find_elements(By.TAG_NAME, "td")]
            for tr in driver.find_elements(By.CSS_SELECTOR, f"#{table} tbody tr")]


def fill(driver: Any, element_id: str, value: str) -> None:
    el = driver.find_element(By.ID, element_id)
    el.clear()
    el.send_keys(value)


def wait(driver: Any, condition: Any, what: str) -> Any:
    return WebDriverWait(driver, WAIT_S, poll_frequency=0.1,  # tables are re-rendered
                         ignored_exceptions=(StaleElementReferenceException,)
                         ).until(condition, message=what)


def full_page_png(driver: Any) -> bytes:
    """The whole page, not just the viewport (DevTools' captureBeyondViewport)."""
    size = driver.execute_script("const e = document.documentElement;"
                                 "return [e.scrollWidth, e.scrollHeight]")
    shot = driver.execute_cdp_cmd("Page.captureScreenshot", {
        "format": "png", "captureBeyondViewport": True,
        "clip": {"x": 0, "y": 0, "width": size[0], "height": size[1], "scale": 1}})
    png = base64.b64decode(shot["data"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return png


def error_shown(driver: Any) -> bool:
    return bool(driver.execute_script("return !document.getElementById('error').hidden"))


def test_compose_run_zyz_goal_shows_stages_and_gif(server: RunningServer, browser: Any,
                                                   tmp_path: Path) -> None:
    d = browser
    d.get(server.url + "/")  # redirects to /ui/; the page itself needs no key
    assert d.current_url.endswith("/ui/")

    # No key yet: the API answers 401 and the page says so.
    wait(d, error_shown, "the 401 of /models shown")
    assert "401 unauthorized" in text(d, "#error") and "API key" in text(d, "#error")
    fill(d, "api-key", KEY)
    d.find_element(By.ID, "key-save").click()
    wait(d, lambda d: len(rows(d, "models-table")) == 3 and rows(d, "models-table")[0][0],
         "the three models listed")
    assert d.execute_script("return sessionStorage.getItem('davenport.apiKey')") == KEY
    models = {r[0]: r for r in rows(d, "models-table")}
    assert set(models) == {"rotate-x", "rotate-y", "rotate-z"}
    assert models["rotate-x"][4] == "25.0% of 4 episodes (untrained)"
    assert "x, y, z" in text(d, "#models-note")

    # The z-y-z goal, planned with zyz; a bad seed first: the service's 422 names the field.
    fill(d, "euler-seq", "zyz")
    for i, angle in enumerate(("40", "60", "-30")):
        fill(d, f"angle-{i}", angle)
    Select(d.find_element(By.ID, "sequence")).select_by_value("zyz")
    fill(d, "steps", "10")
    Select(d.find_element(By.ID, "video-size")).select_by_value("160")
    fill(d, "seed", "-1")
    d.find_element(By.ID, "run").click()
    wait(d, lambda d: error_shown(d) and "seed" in text(d, "#error .field-name"),
         "the 422 naming seed")
    assert "422 invalid_field" in text(d, "#error")
    assert d.find_element(By.ID, "seed").get_attribute("aria-invalid") == "true"
    assert rows(d, "plan-table")[0][1] == "z"  # the plan came back before the episode failed

    fill(d, "seed", "7")
    mode = Select(d.find_element(By.ID, "mode"))
    assert mode.first_selected_option.get_attribute("value") == "converge"  # the API's default
    mode.select_by_value("open_loop")  # the paper's: one planned stage each, steps as asked
    wait(d, lambda d: not d.find_element(By.ID, "run").get_attribute("disabled"), "idle")
    d.execute_script(SEE_PROGRESS)
    d.find_element(By.ID, "run").click()
    wait(d, lambda d: d.execute_script(
        "const img = document.getElementById('video');"
        "return !img.hidden && img.complete && img.naturalWidth > 0"), "the GIF decoded")
    wait(d, lambda d: d.execute_script("return document.getElementById('progress-box').hidden"),
         "the progress indicator gone")

    assert not error_shown(d), text(d, "#error")
    seen = d.execute_script("return window.progressSeen")
    assert any("running the episode" in t for t in seen), seen
    assert any("rendering the GIF" in t for t in seen), seen
    plan = rows(d, "plan-table")
    assert [r[1] for r in plan] == ["z", "y", "z"]
    assert plan[1][2].startswith("60.0°")
    episode = rows(d, "episode-table")
    assert [r[1] for r in episode] == ["z", "y", "z"]
    assert [r[3] for r in episode] == ["rotate-z", "rotate-y", "rotate-z"]
    assert all(r[4] == "10" and r[5] in ("✓ yes", "✗ no") and "rad" in r[6]
               for r in episode), episode
    assert "seed 7" in text(d, "#episode-summary")
    src = d.find_element(By.ID, "video").get_attribute("src")
    assert src.startswith("blob:")
    assert d.execute_script("return document.getElementById('video').naturalWidth") == 160
    assert not d.find_element(By.ID, "scrub").get_attribute("disabled")  # trajectory loaded

    # No script error, no CSP violation; the 401 and 422 are the only failed loads.
    severe = [e["message"] for e in d.get_log("browser") if e["level"] == "SEVERE"]
    unexpected = [m for m in severe if not ("Failed to load resource" in m
                                            and ("401" in m or "422" in m))]
    assert not unexpected, unexpected

    assert d.execute_script("return getComputedStyle(document.getElementById('progress-box'))"
                            ".display") == "none"
    shot = tmp_path / "ui.png"
    shot.write_bytes(full_page_png(d))
    if out := os.environ.get("UI_SCREENSHOT"):
        from PIL import Image

        with Image.open(shot) as image:
            image.convert("RGB").quantize(colors=128).save(out, optimize=True)
