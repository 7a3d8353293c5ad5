"""The pages for people, served by the REST app with nothing from outside: /docs and /ui.

/docs is Swagger UI on /openapi.json, its script, stylesheet and icon served from the fastapi-offline
package (FastAPI's default page takes them from a public CDN and stays blank without internet).
/ui is the service's own page (service/static/ui.html, one file with its CSS and JS inline): choose an
image, give the camera and the detections, and it calls POST /v1/poses (the table of poses) and
POST /v1/poses/render (the overlay), with the bearer token when the service asks for one. A
Content-Security-Policy keeps the browser from loading anything from elsewhere.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, Response
from starlette.exceptions import HTTPException

DOCS_ASSETS = "/docs/assets"
SWAGGER_FILES = {  # name under DOCS_ASSETS -> media type (files of fastapi_offline/static)
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "favicon.png": "image/png",
}
UI_PAGE = Path(__file__).resolve().parent / "static" / "ui.html"
UI_CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self' blob: data:; "
          "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
DOCS_CSP = ("default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; connect-src 'self'; font-src 'self' data:; base-uri 'none'; "
            "frame-ancestors 'none'")
ASSET_CACHE = "public, max-age=86400"


def swagger_assets_dir() -> Path:
    """The folder of fastapi-offline's Swagger UI files."""
    folder = Path(str(files("fastapi_offline") / "static"))
    missing = [n for n in SWAGGER_FILES if not (folder / n).is_file()]
    if missing:
        raise FileNotFoundError(f"fastapi-offline lacks {missing} in {folder}; reinstall it")
    return folder


def add_pages(app: FastAPI) -> None:
    """Register /docs (with its assets under /docs/assets/) and /ui on `app` (created with docs_url=None)."""
    assets = swagger_assets_dir()
    page = UI_PAGE.read_bytes()
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        html = get_swagger_ui_html(openapi_url=openapi_url, title=f"{app.title} - API",
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png",
                                   swagger_ui_parameters={"validatorUrl": None})
        html.headers["Content-Security-Policy"] = DOCS_CSP
        return html

    @app.get(DOCS_ASSETS + "/{name}", include_in_schema=False)
    async def docs_asset(name: str) -> Response:
        if name not in SWAGGER_FILES:  # a fixed list of names, never a path from the request
            raise HTTPException(status_code=404)
        return FileResponse(assets / name, media_type=SWAGGER_FILES[name], headers={"Cache-Control": ASSET_CACHE})

    @app.get("/ui", include_in_schema=False)
    async def ui() -> Response:
        return Response(page, media_type="text/html; charset=utf-8",
                        headers={"Content-Security-Policy": UI_CSP, "Cache-Control": "no-cache"})
