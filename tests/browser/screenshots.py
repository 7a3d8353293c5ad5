"""Screenshots of /docs and /ui by headless Chromium with the network off (docs/docs.png, docs/ui.png).

    .venv/bin/python -m tests.browser.screenshots [OUT_DIR]    # default: docs/

The service runs the bundled default model on the CPU; /ui gets the demo scene (`pvit6d demo-scene`).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from service.settings import ServiceSettings
from tests.browser import pages
from tests.browser.chromium import chromium, missing_reason
from tests.service.server_thread import ServerThread

REPO = Path(__file__).resolve().parents[2]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", type=Path, default=REPO / "docs")
    args = parser.parse_args()
    why = missing_reason()
    if why is not None:
        parser.error(f"no headless browser: {why}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    settings = ServiceSettings(host="127.0.0.1", http_port=0, grpc_port=0, device="cpu", precision="fp32",
                               warmup_batch_sizes=(1,), log_level="warning")
    srv = ServerThread(settings).start()
    try:
        with tempfile.TemporaryDirectory(prefix="pvit6d-screenshots-") as tmp:
            scene = pages.demo_scene(Path(tmp) / "scene")
            with chromium(1280, 860) as browser:
                pages.open_docs(browser, srv.http_url)
                browser.save_screenshot(str(args.out_dir / "docs.png"))
            with chromium(1400, 1120) as browser:
                browser.get(srv.http_url + "/ui")
                pages.upload_scene(browser, scene)
                pages.run(browser)
                pages.pose_rows(browser)
                browser.save_screenshot(str(args.out_dir / "ui.png"))
    finally:
        srv.stop()
    print(f"wrote {args.out_dir / 'docs.png'} and {args.out_dir / 'ui.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
