"""/docs and /ui over HTTP (no browser): every asset they name is the service's own and is served; the
browser is told (Content-Security-Policy) to load nothing from elsewhere. tests/browser renders them."""

from __future__ import annotations

import re

import httpx
import pytest

from service.ui import DOCS_ASSETS, SWAGGER_FILES, UI_PAGE
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator

TOKEN = "pages-test-token-0123456789"
_LINKS = re.compile(r"""\b(?:src|href)=["']([^"']+)["']|\burl\(\s*["']?([^"')]+)""")  # attributes, CSS url()


def links(html: str) -> list[str]:
    return [a or b for a, b in _LINKS.findall(html)]


def test_docs_take_swagger_ui_from_the_service_itself(server):
    page = httpx.get(server.http_url + "/docs")
    assert page.status_code == 200 and "SwaggerUIBundle" in page.text
    named = links(page.text)
    assert named and all(u.startswith(DOCS_ASSETS + "/") for u in named), named
    assert "cdn." not in page.text and "https://" not in page.text
    assert "default-src 'none'" in page.headers["content-security-policy"]
    for name, media in SWAGGER_FILES.items():
        asset = httpx.get(f"{server.http_url}{DOCS_ASSETS}/{name}")
        assert asset.status_code == 200 and asset.headers["content-type"] == media and len(asset.content) > 1000
    assert f"{DOCS_ASSETS}/swagger-ui-bundle.js" in named and f"{DOCS_ASSETS}/swagger-ui.css" in named


@pytest.mark.parametrize("name", ["x.js", "..%2Fapp.py", "swagger-ui-bundle.js.map"])
def test_only_the_listed_assets_are_served(server, name):
    r = httpx.get(f"{server.http_url}{DOCS_ASSETS}/{name}")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_the_ui_is_one_file_that_loads_nothing_from_elsewhere(server):
    page = httpx.get(server.http_url + "/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.content == UI_PAGE.read_bytes()
    external = [u for u in links(page.text) if not u.startswith(("/", "data:", "#"))]
    assert not external, external
    assert not re.search(r"""["'(]\s*(https?:)?//""", page.text), "the page names an outside URL"
    csp = page.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp
    for route in ("/v1/poses", "/v1/poses/render", "/v1/model", "/v1/objects"):
        assert f'"{route}"' in page.text  # the public API, nothing else


def test_the_pages_are_open_and_the_api_behind_them_asks_for_the_token(checkpoint_dir):
    srv = ServerThread(server_settings(checkpoint_dir, api_token=TOKEN), load=StubEstimator).start()
    try:
        for path in ("/ui", "/docs", f"{DOCS_ASSETS}/swagger-ui.css"):
            assert httpx.get(srv.http_url + path).status_code == 200, path
        assert httpx.get(srv.http_url + "/v1/model").status_code == 401
        assert httpx.get(srv.http_url + "/v1/model", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        spec = httpx.get(srv.http_url + "/openapi.json").json()
        assert not {"/ui", "/docs"} & set(spec["paths"])
        assert spec["paths"]["/v1/poses"]["post"]["security"] == [{"bearer": []}]
    finally:
        srv.stop()
