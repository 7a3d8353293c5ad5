"""What a person does on the service's pages, for the browser test and the screenshots: the demo scene
made by `pvit6d demo-scene`, /ui filled in with its files and run, /docs waited for."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

TIMEOUT_S = 60


def demo_scene(out: Path) -> Path:
    """`pvit6d demo-scene OUT` (rendered with OSMesa): scene.png, camera.txt, detections.json."""
    proc = subprocess.run([sys.executable, "-m", "pvit6d", "demo-scene", str(out)], capture_output=True, text=True,
                          env={**os.environ, "PYOPENGL_PLATFORM": "osmesa"}, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"pvit6d demo-scene failed: {proc.stderr[-2000:]}")
    return out


def wait(driver: Any, condition: Any, what: str) -> Any:
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, TIMEOUT_S, poll_frequency=0.1).until(condition, message=f"timed out: {what}")


def open_docs(driver: Any, base_url: str) -> str:
    """Load /docs and wait for Swagger UI to render the API's title; returns it."""
    from selenium.webdriver.common.by import By

    driver.get(base_url + "/docs")
    title = wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, ".swagger-ui .info .title"),
                 "Swagger UI's title on /docs")
    wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, ".opblock-summary-path"), "the routes on /docs")
    return title[0].text


def upload_scene(driver: Any, scene: Path) -> None:
    """Choose the scene's image, camera.txt and detections.json in the page's file inputs."""
    from selenium.webdriver.common.by import By

    driver.find_element(By.ID, "image").send_keys(str(scene / "scene.png"))
    driver.find_element(By.ID, "camera-file").send_keys(str(scene / "camera.txt"))
    driver.find_element(By.ID, "detections-file").send_keys(str(scene / "detections.json"))
    for field in ("camera", "detections"):
        wait(driver, lambda d, f=field: d.find_element(By.ID, f).get_attribute("value").strip(),
             f"the {field} file read into its text field")


def run(driver: Any, threshold: str | None = None, token: str | None = None) -> None:
    """Set the threshold and the token (when given) and press Estimate."""
    from selenium.webdriver.common.by import By

    if threshold is not None:
        box = driver.find_element(By.ID, "min-confidence")
        box.clear()
        box.send_keys(threshold)
    if token is not None:
        box = driver.find_element(By.ID, "token")
        box.clear()
        box.send_keys(token)
    driver.find_element(By.ID, "run").click()


def pose_rows(driver: Any) -> list[dict[str, Any]]:
    """Wait for the table of poses and the overlay; each row's detection, obj_id, confidence and cells."""
    from selenium.webdriver.common.by import By

    wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#poses tbody tr[data-obj-id]")
         and d.execute_script("const i = document.getElementById('overlay');"
                              "return i.dataset.source === 'render' && i.complete && i.naturalWidth > 0"
                              " && !document.getElementById('run').disabled"),
         "the table of poses and the overlay on /ui")
    rows = []
    for tr in driver.find_elements(By.CSS_SELECTOR, "#poses tbody tr[data-obj-id]"):
        rows.append({"detection": int(tr.get_attribute("data-detection")),
                     "obj_id": int(tr.get_attribute("data-obj-id")),
                     "confidence": float(tr.get_attribute("data-confidence")),
                     "cells": [td.text for td in tr.find_elements(By.TAG_NAME, "td")]})
    return rows
