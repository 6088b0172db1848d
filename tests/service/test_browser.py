"""The gallery in a real browser: Debian's Chromium (headless, driven by Playwright, never a downloaded
browser) opens the gallery, a shape page and the ops page of the mined catalogue; thumbnails, overlays
and the 3D view must load, with no console error and no failed request. Screenshots go to the test's
temporary folder. Without Chromium the test skips, unless SHAPEMINER_REQUIRE_BROWSER=1 (CI)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Run, Shape
from miner_core.service import context
from tests.requirements import need
from tests.service.conftest import Mined

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_ARGS = ["--headless", "--no-sandbox", "--disable-gpu"]


def _need(ok: bool, reason: str) -> None:
    need(ok, reason, "SHAPEMINER_REQUIRE_BROWSER")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _need(CHROMIUM is not None, "Debian's chromium is not installed (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _need(False, "playwright (the browser driver) is not installed")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        yield b
        b.close()


class Page:
    """A browser page that records console errors, page errors and failed requests."""

    def __init__(self, browser: Any) -> None:
        self.page = browser.new_page(viewport={"width": 1280, "height": 900})
        self.problems: list[str] = []
        self.page.on(
            "console", lambda m: self.problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None
        )
        self.page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        self.page.on("requestfailed", lambda r: self.problems.append(f"request failed: {r.url}"))
        self.page.on(
            "response", lambda r: self.problems.append(f"HTTP {r.status}: {r.url}") if r.status >= 400 else None
        )


def test_gallery_shape_and_ops_pages_in_chromium(browser: Any, mined_sqlite: Mined, tmp_path: Path) -> None:
    from miner_core.service.app import create_app
    from miner_core.service.server import serving

    _need(context.VIEWER_FILE.is_file(), "the 3D viewer is not vendored (make vendor)")
    factory = open_catalogue(mined_sqlite.database_url)
    with factory() as s:
        n_shapes = s.scalar(select(func.count()).select_from(Shape))
        n_runs = s.scalar(select(func.count()).select_from(Run))
        first = s.scalar(select(Shape.id).order_by(Shape.reprojection_loss))
    with serving(create_app(mined_sqlite.settings())) as base:
        p = Page(browser)
        p.page.goto(base + "/", wait_until="networkidle")
        thumbs = p.page.eval_on_selector_all("img.thumb", "els => els.map(e => [e.complete, e.naturalWidth])")
        assert len(thumbs) == n_shapes and all(done and w == 128 for done, w in thumbs), thumbs
        p.page.screenshot(path=str(tmp_path / "gallery.png"), full_page=True)

        p.page.goto(f"{base}/shapes/{first}", wait_until="networkidle")
        p.page.wait_for_function("() => { const v = document.querySelector('model-viewer'); return v && v.loaded; }",
                                 timeout=60_000)  # fmt: skip
        assert p.page.evaluate("() => document.querySelector('model-viewer').modelIsVisible")
        overlays = p.page.eval_on_selector_all("img.overlay", "els => els.map(e => e.complete && e.naturalWidth)")
        assert overlays and all(w == 64 for w in overlays), overlays
        frames = {p.page.get_attribute("#turntable", "src")}
        for _ in range(20):
            p.page.wait_for_timeout(150)
            frames.add(p.page.get_attribute("#turntable", "src"))
        assert len(frames) >= 2  # the turntable turns
        p.page.screenshot(path=str(tmp_path / "shape.png"), full_page=True)

        p.page.goto(base + "/ops", wait_until="networkidle")
        assert p.page.locator("table.runs tr").count() == n_runs + 1
        assert p.page.locator("#error-histogram rect").count() == 10
        p.page.screenshot(path=str(tmp_path / "ops.png"), full_page=True)
        assert p.problems == []
    for name in ("gallery", "shape", "ops"):
        assert (tmp_path / f"{name}.png").stat().st_size > 5000


def test_shape_page_without_the_viewer_bundle_says_so(mined_sqlite: Mined, monkeypatch: pytest.MonkeyPatch) -> None:
    from miner_core.service.app import create_app

    monkeypatch.setattr(context, "VIEWER_FILE", Path("/nonexistent/model-viewer.min.js"))
    c = TestClient(create_app(mined_sqlite.settings()))
    html = c.get("/shapes/1").text
    assert "3D view unavailable" in html and "model-viewer.min.js" not in html and "<model-viewer" not in html
    assert 'class="thumb"' in html and 'class="overlay"' in html  # the rest of the page is there


def test_ops_and_run_pages_show_a_running_runs_progress_moving(browser: Any, mined_sqlite: Mined,
                                                               tmp_path: Path) -> None:  # fmt: skip
    """A run in progress (its progress written by the same tracker the flows use) appears on /ops and its page;
    as its stages advance the pages follow within a few polls, without a reload, and when it ends it leaves
    the in-progress table and its row in the recent runs turns succeeded."""
    from miner_core.catalogue.lifecycle import Heartbeat, RunTracker, finish_run, start_run
    from miner_core.service.app import create_app
    from miner_core.service.server import serving

    db = f"sqlite:///{tmp_path}/live.db"
    factory = open_catalogue(db)
    start_run(factory, "live-chair", "prompt", prompt="chair")
    track = RunTracker(factory, "live-chair")
    track.begin("masks", total=40)
    track.advance("masks", 5)
    cell = '#active-runs tr[data-run="live-chair"] td.progress'
    with Heartbeat(factory, "live-chair", 1.0), serving(create_app(mined_sqlite.settings(database_url=db))) as base:
        p = Page(browser)
        p.page.goto(base + "/ops", wait_until="networkidle")
        assert "masks 5/40 images" in p.page.inner_text(cell)
        p.page.evaluate("() => { window.__notReloaded = true; }")
        track.advance("masks", 20)
        p.page.wait_for_function(f"() => document.querySelector('{cell}').innerText.includes('masks 20/40')",
                                 timeout=15_000)  # fmt: skip
        assert p.page.evaluate(f"() => document.querySelector('{cell}').querySelector('progress').value") == 20
        track.end("masks", done=40)
        track.begin("group", total=40)
        p.page.wait_for_function(
            f"() => document.querySelector('{cell}').innerText.includes('group 0/40')", timeout=15_000
        )
        assert p.page.inner_text('#active-runs tr[data-run="live-chair"] td.current-stage') == "group"
        p.page.screenshot(path=str(tmp_path / "ops-live.png"), full_page=True)

        r = Page(browser)
        r.page.goto(base + "/runs/live-chair", wait_until="networkidle")
        assert r.page.inner_text('#stages tr[data-stage="masks"]').split("\t")[:3] == ["masks", "40", "40"]
        track.advance("group", 12)
        r.page.wait_for_function(
            """() => { const row = document.querySelector('#stages tr[data-stage="group"]');
                       return row && row.children[1].innerText === '12'; }""",
            timeout=15_000,
        )
        r.page.screenshot(path=str(tmp_path / "run-live.png"), full_page=True)

        finish_run(factory, "live-chair")
        p.page.wait_for_function(
            "() => !document.querySelector('#active-runs tr[data-run=\"live-chair\"]')", timeout=15_000
        )
        status = 'table.runs tr[data-run="live-chair"] td.status'
        p.page.wait_for_function(f"() => document.querySelector('{status}').innerText === 'succeeded'", timeout=15_000)
        assert p.page.evaluate("() => window.__notReloaded === true")  # refreshed in place, never reloaded
        assert p.problems == [] and r.problems == []
    assert (tmp_path / "ops-live.png").stat().st_size > 5000
