"""The research dashboard in a real Chromium: a phone's width, create and start, learning curves (issue 29)."""

from __future__ import annotations

import pytest
from sqlmodel import Session

from app.store import db
from tests.e2e.test_label_flow import CHROMIUM_ARGS, server  # noqa: F401 - the fixture

pytestmark = pytest.mark.slow


def test_the_dashboard_fits_a_phone(server, tmp_path):  # noqa: F811 - the imported fixture
    """Issue 29: at 375×740 the page does not scroll sideways; wide tables scroll inside their own box."""
    from playwright.sync_api import sync_playwright

    from app.store.models import Metric
    from app.store.users import create_user

    engine = db.make_engine(f"sqlite:///{server['db']}")
    password = db.transact(engine, create_user, "res", "researcher")
    with Session(engine) as s:  # a training curve, and a single evaluation point
        s.add_all([Metric(run_id="e2e", env_step=1000 * i, labels_used=5 * i, episode_return=10.0 * i)
                   for i in range(1, 5)])
        s.add(Metric(run_id="e2e", kind="eval", env_step=4000, labels_used=20, episode_return=123.0, success=None))
        s.commit()
    engine.dispose()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 375, "height": 740})
        page.goto(server["url"] + "/login")
        page.fill("input[name=username]", "res")
        page.fill("input[name=password]", password)
        page.click("button[type=submit]")
        page.wait_for_function("() => document.querySelectorAll('#runs tbody tr').length >= 1")
        page.screenshot(path=str(tmp_path / "dashboard_375.png"))
        widths = page.evaluate("""() => ({page: document.documentElement.scrollWidth,
            wrap: document.querySelector('#runs').parentElement.clientWidth,
            table: document.querySelector('#runs').scrollWidth})""")
        # "Create and start": one click makes a running run (env and method are picked from lists)
        page.select_option("#new-run select[name=env]", "cartpole_swingup")
        page.select_option("#new-run select[name=method]", "pebble")
        page.click("#new-run button[value=start]")
        page.wait_for_function("""() => [...document.querySelectorAll('#runs tbody tr')].some(
            tr => tr.textContent.includes('cartpole_swingup') && tr.textContent.includes('running'))""")
        row = page.locator("#runs tbody tr", has_text="cartpole_swingup")
        assert row.locator("button", has_text="Start").is_disabled()
        assert row.locator("button", has_text="Stop").is_enabled()
        # Learning curves (uPlot): from the evaluation once there is one, axis titles with units, one point shows
        page.set_viewport_size({"width": 1280, "height": 800})
        page.locator("#runs tbody tr", has_text="walker_walk").locator("button", has_text="Plot").click()
        page.wait_for_function("() => document.querySelectorAll('#plot-return-steps .uplot').length === 1"
                               " && document.getElementById('plot-return-steps').dataset.empty === ''")
        page.locator("#plot-return-steps").scroll_into_view_if_needed()
        page.screenshot(path=str(tmp_path / "curves_1280.png"))
        steps_axes = page.inner_text("#plot-return-steps")
        caption = page.inner_text("#cap-return-steps")
        # A refused setting is said next to the form, on the field, with how to fix it; a good one clears it
        page.fill("#gold-first", "2")
        page.fill("#gold-pass", "5")
        page.click("#instruction-form button[type=submit]")
        page.wait_for_selector("#labeling-error:not([hidden])")
        refusal = page.inner_text("#labeling-error")
        invalid = page.get_attribute("#gold-pass", "aria-invalid")
        page.fill("#gold-pass", "2")
        page.click("#instruction-form button[type=submit]")
        page.wait_for_selector("#labeling-error", state="hidden")
        assert page.get_attribute("#gold-pass", "aria-invalid") is None
        browser.close()
    assert "gold_pass (5) cannot exceed gold_first (2)" in refusal and invalid == "true", refusal
    assert "env steps" in steps_axes and "eval return (true reward)" in steps_axes, steps_axes
    assert caption == "Evaluation return (mean action) vs env steps"
    assert widths["page"] <= 375 and widths["wrap"] <= 375, widths
    print("screenshots in", tmp_path, widths)
