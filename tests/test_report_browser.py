"""report.html in a real browser: headless Chromium, network off, software WebGL.

Skipped (with the reason) only when no Chromium is installed; CI installs Debian's
``chromium``. The driver (tests/support/browser.py) speaks the DevTools protocol over a
pipe and records JavaScript exceptions, console errors, error-level log entries and every
URL requested; the last tests show that each check can fail.
"""

from __future__ import annotations

import _report_data as D
import numpy as np
import pytest

from needlenav.cli import main
from support.browser import find_chromium, open_page, png_pixels
from needlenav.scene.loading import load_scene

pytestmark = pytest.mark.skipif(find_chromium() is None,
                                reason="no Chromium on PATH (apt-get install chromium); CI installs it")

CHECKS = {
    "canvases": "document.querySelectorAll('#view3d canvas, #needle3d canvas').length",
    "webgl_message": "document.body.innerText.includes('WebGL is not supported')",
    "figure_errors": "document.querySelectorAll('p.error').length",
    "failed": "window.needlenavFailed === true",
}


def _offline_only(requests) -> list[str]:
    return [u for u in requests if not (u.startswith("file://") or u.startswith("data:"))]


def _not_blank(png: bytes, min_std: float = 8.0, min_colours: int = 100):
    px = png_pixels(png)
    colours = len(np.unique(px.reshape(-1, 3), axis=0))
    assert px.std() > min_std and colours > min_colours, (px.std(), colours)


@pytest.fixture(scope="module")
def planning_report(tmp_path_factory):
    folder = tmp_path_factory.mktemp("browser_plan")
    paths = D.make_scene(folder / "scene")
    scene = load_scene(obstacles=paths["obstacles"], brain=paths["brain"])
    D.make_plan(folder / "plan", paths, clearance=scene.clearance.clearance)
    assert main(["report", str(folder / "plan")]) == 0
    return folder / "plan" / "report.html"


def test_planning_report_renders_3d_view_without_errors_offline(planning_report):
    run = open_page(planning_report, element_selector="#view3d", expressions=CHECKS, full_page=False)
    assert run.seconds_to_ready is not None, "the page never set window.needlenavReady"
    assert run.errors == (), run.errors
    assert _offline_only(run.requests) == []
    assert run.values["canvases"] > 0 and run.values["webgl_message"] is False
    assert run.values["figure_errors"] == 0 and run.values["failed"] is False
    _not_blank(run.element_png)  # the 3D view itself drew something
    _not_blank(run.screenshot_png)


def test_estimation_report_renders_without_errors_offline(tmp_path):
    est = D.make_estimate(tmp_path, n_rows=60)
    assert main(["report", str(est)]) == 0
    run = open_page(tmp_path / "report.html", element_selector="#needle3d", expressions=CHECKS, full_page=False)
    assert run.seconds_to_ready is not None
    assert run.errors == (), run.errors
    assert _offline_only(run.requests) == []
    assert run.values["canvases"] > 0 and run.values["webgl_message"] is False
    _not_blank(run.element_png, min_colours=50)


# ------------------------------------------------------------------------ the checks can fail


def test_driver_reports_javascript_exceptions_and_console_errors(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text("<!DOCTYPE html><html><body><p>x</p><script>console.error('bad thing');"
                    "window.needlenavReady = true; setTimeout(function(){ undefinedFunction(); }, 10);"
                    "</script></body></html>")
    run = open_page(page, settle_s=1.0, full_page=False)
    text = " ".join(run.errors)
    assert "bad thing" in text and "undefinedFunction" in text


def test_driver_sees_a_blank_page_as_blank(tmp_path):
    page = tmp_path / "blank.html"
    page.write_text("<!DOCTYPE html><html><body><script>window.needlenavReady = true;</script></body></html>")
    run = open_page(page, settle_s=0.3, full_page=False)
    with pytest.raises(AssertionError):
        _not_blank(run.screenshot_png)


def test_a_page_that_needs_a_cdn_fails_with_the_network_off(tmp_path):
    page = tmp_path / "cdn.html"
    page.write_text('<!DOCTYPE html><html><head><script src="https://cdn.plot.ly/plotly-2.35.2.min.js"></script>'
                    "</head><body><div id='v'></div><script>Plotly.newPlot('v', [{y: [1, 2]}]);"
                    "window.needlenavReady = true;</script></body></html>")
    run = open_page(page, settle_s=0.5, ready_expression="document.readyState === 'complete'", full_page=False)
    assert _offline_only(run.requests) == ["https://cdn.plot.ly/plotly-2.35.2.min.js"]
    assert run.values == {} and run.seconds_to_ready is not None
    assert any("Plotly is not defined" in e for e in run.errors), run.errors
