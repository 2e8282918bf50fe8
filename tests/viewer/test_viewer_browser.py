"""The page in a real browser: headless Chromium (Debian's chromium + chromium-driver) through
selenium loads it, drags on the canvas, and the screenshots show the cloth and a changed view."""
import io
import shutil
import time

import numpy as np
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.keys import Keys

from .support import GRID_VOXEL, Server

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
BACKGROUND = (0x30, 0x30, 0x30)  # the page's default background colour
WAIT_S = 90


@pytest.fixture(scope="module")
def server():
    s = Server("--voxel-size", str(GRID_VOXEL))
    yield s
    status, err = s.stop()
    assert status == 0, err


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None or DRIVER is None:
        pytest.skip("no chromium or chromedriver on PATH: install Debian's chromium and chromium-driver "
                    "(apt-get install chromium chromium-driver; .ci/run does)")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=900,600"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    yield driver
    driver.quit()


def page_state(driver) -> dict:
    return driver.execute_script("const d = document.body.dataset; return {frames: +(d.frames || 0), "
                                 "still: +(d.stillFrames || 0), mode: d.lastMode, error: d.error || null, "
                                 "progress: document.getElementById('progress').textContent};")


def wait_for(driver, done, what: str) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < WAIT_S:
        state = page_state(driver)
        assert state["error"] is None, state["error"]
        if done(state):
            return state
        time.sleep(0.1)
    raise AssertionError(f"no {what} within {WAIT_S} s: {state}")


def canvas_pixels(driver) -> np.ndarray:
    from PIL import Image

    png = driver.find_element("id", "canvas").screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def cloth_fraction(pixels: np.ndarray) -> float:
    """Share of the canvas that is not the background colour."""
    return float((np.abs(pixels - np.array(BACKGROUND)).max(axis=-1) > 12).mean())


def drag(driver, dx: int, dy: int, shift: bool = False) -> None:
    canvas = driver.find_element("id", "canvas")
    chain = ActionChains(driver, duration=20).move_to_element(canvas)
    if shift:
        chain = chain.key_down(Keys.SHIFT)
    chain = chain.click_and_hold()
    for _ in range(8):
        chain = chain.move_by_offset(dx // 8, dy // 8)
    chain = chain.release()
    if shift:
        chain = chain.key_up(Keys.SHIFT)
    chain.perform()


def still_after(driver, before: dict, what: str) -> dict:
    """The page once it has drawn a still frame newer than ``before``'s."""
    return wait_for(driver, lambda s: s["still"] > before["still"], what)


def test_page_draws_the_cloth_and_dragging_orbits(server, browser):
    browser.get(server.url)
    first = wait_for(browser, lambda s: s["still"] >= 1, "first frame")
    before = canvas_pixels(browser)
    assert cloth_fraction(before) > 0.05
    drag(browser, 160, 40)
    moved = still_after(browser, first, "still frame after the drag")
    after = canvas_pixels(browser)
    assert moved["frames"] - moved["still"] >= 1  # coarse frames were drawn while dragging
    assert cloth_fraction(after) > 0.05
    assert np.abs(after - before).mean() > 3  # the view changed


def test_shift_drag_pans_and_double_click_frames(server, browser):
    start = page_state(browser)
    before = canvas_pixels(browser)
    drag(browser, 120, 0, shift=True)
    panned = still_after(browser, start, "still frame after the pan")
    after = canvas_pixels(browser)
    assert np.abs(after - before).mean() > 3
    ActionChains(browser).double_click(browser.find_element("id", "canvas")).perform()
    still_after(browser, panned, "still frame after the double-click")
    assert cloth_fraction(canvas_pixels(browser)) > 0.05


def test_voxels_mode_voxelizes_with_progress(server, browser):
    start = page_state(browser)
    browser.execute_script(  # record what the progress box says, then switch the mode as a user would
        "window.progressSeen = []; const box = document.getElementById('progress');"
        "new MutationObserver(() => window.progressSeen.push(box.textContent))"
        "  .observe(box, {childList: true, subtree: true, characterData: true});"
        "const m = document.getElementById('mode'); m.value = 'voxels'; m.dispatchEvent(new Event('change'));")
    state = wait_for(browser, lambda s: s["still"] > start["still"] and s["mode"] == "voxels", "voxel frame")
    seen = browser.execute_script("return window.progressSeen;")
    assert any(text.startswith("voxelizing the grid: voxelize 2/3") for text in seen), seen
    assert state["progress"] == ""  # the progress row went away when the grid was done
    assert cloth_fraction(canvas_pixels(browser)) > 0.02


def test_an_error_from_the_server_is_shown_on_the_page(server, browser):
    browser.execute_script("window.clvoxView.ws.send(JSON.stringify({type: 'dance'}));")
    t0 = time.monotonic()
    while not browser.find_element("id", "error").is_displayed():
        assert time.monotonic() - t0 < WAIT_S, "no error shown"
        time.sleep(0.1)
    assert browser.find_element("id", "error-text").text == "type: must be view or prep, got 'dance'"
    browser.find_element("id", "error-close").click()
    assert not browser.find_element("id", "error").is_displayed()
