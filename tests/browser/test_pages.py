"""The pages in a real browser with the network off: /docs renders from packaged assets, and on /ui a
person uploads the demo scene, is asked for the API token, and gets the poses and the overlay.

The service runs the bundled default model (it knows the demo parts) behind PVIT6D_API_TOKEN; the page's
table is checked against the answer of POST /v1/poses to the same request, and every URL the browser
requested against the service's own origin.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.settings import ServiceSettings
from tests.browser import pages
from tests.browser.chromium import chromium, missing_reason, requested_urls
from tests.service.server_thread import ServerThread

_why = missing_reason()
pytestmark = [pytest.mark.render, pytest.mark.skipif(_why is not None, reason=f"no headless browser: {_why}")]
TOKEN = "ui-test-token-0123456789"


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pages.demo_scene(tmp_path_factory.mktemp("demo") / "scene")


@pytest.fixture(scope="module")
def service() -> Iterator[ServerThread]:
    settings = ServiceSettings(host="127.0.0.1", http_port=0, grpc_port=0, device="cpu", precision="fp32",
                               warmup_batch_sizes=(1,), log_level="warning", api_token=TOKEN)
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


@pytest.fixture
def browser() -> Iterator[Any]:
    with chromium() as driver:
        yield driver


def foreign(urls: list[str], origin: str) -> list[str]:
    """The network requests (http, https, ws) to anywhere but `origin` (not chrome://, blob:, data:)."""
    return [u for u in urls if u.startswith(("http:", "https:", "ws:", "wss:")) and not u.startswith(origin + "/")]


def test_docs_render_with_the_network_off(service, browser):
    title = pages.open_docs(browser, service.http_url)
    assert "PViT-6D pose service" in title
    paths = {e.text for e in browser.find_elements("css selector", ".opblock-summary-path")}
    assert {"/v1/poses", "/v1/poses/render", "/v1/objects"} <= paths
    urls = requested_urls(browser)
    assert any(u.endswith("/docs/assets/swagger-ui-bundle.js") for u in urls), urls
    assert not foreign(urls, service.http_url)


def test_the_page_asks_for_the_token_and_shows_the_poses_of_the_demo_scene(service, browser, scene):
    from selenium.webdriver.common.by import By

    browser.get(service.http_url + "/ui")
    box = pages.wait(browser, lambda d: d.find_element(By.ID, "token-box").is_displayed()
                     and d.find_element(By.ID, "token-box"), "the page asking for the token")
    assert "API token" in box.text
    pages.upload_scene(browser, scene)

    pages.run(browser, threshold="0", token="not-the-token-0123456")
    error = pages.wait(browser, lambda d: d.find_element(By.ID, "error").text, "the refusal of a wrong token")
    assert "unauthenticated" in error

    pages.run(browser, token=TOKEN)
    rows = pages.pose_rows(browser)
    camera = [float(v) for v in (scene / "camera.txt").read_text().split(",")]
    request = {"camera": dict(zip(("fx", "fy", "cx", "cy"), camera, strict=True)),
               "detections": json.loads((scene / "detections.json").read_text()), "min_confidence": 0.0}
    answer = httpx.post(service.http_url + "/v1/poses", headers={"Authorization": f"Bearer {TOKEN}"},
                        files={"image": ("scene.png", (scene / "scene.png").read_bytes()),
                               "request": (None, json.dumps(request), "application/json")}, timeout=60).json()
    assert answer["poses"] and len(answer["poses"]) == len(request["detections"])
    assert [(r["detection"], r["obj_id"]) for r in rows] == [(p["detection"], p["obj_id"]) for p in answer["poses"]]
    for row, pose in zip(rows, answer["poses"], strict=True):
        assert row["confidence"] == pytest.approx(pose["confidence"], abs=1e-4)
        assert row["cells"][2] == f"{row['confidence']:.3f}"  # as shown
        assert row["cells"][1].startswith(str(pose["obj_id"]))
    overlay = browser.execute_script("const i = document.getElementById('overlay'); return [i.naturalWidth, "
                                     "i.naturalHeight];")
    assert overlay == [640, 480]
    assert "pose(s)" in browser.find_element(By.ID, "status").text
    assert not foreign(requested_urls(browser), service.http_url)
