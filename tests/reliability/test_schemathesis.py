"""Property-based fuzzing of the REST API from its own OpenAPI schema (schemathesis, Python API),
against `python -m service` (real model) in its own process: at least 200 examples per operation,
schema-conforming (positive) and schema-violating (negative), and no answer is a server error (5xx).

Generated images are random bytes and generated cameras mostly invalid; so that the positive examples
also reach the model, every other one gets a real PNG and a valid camera in place of the generated ones. An operation
without parameters has exactly one possible request: it is sent 200 times.
"""

from __future__ import annotations

import base64
from collections import Counter

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.modes import GenerationMode

from tests.reliability.conftest import sized
from tests.service import images

pytestmark = pytest.mark.reliability

EXAMPLES = int(sized(200, 40))
PNG = images.png(images.scene(1))


def with_real_image(case, n: int) -> None:
    """Every other example: a decodable image and a valid camera in place of the generated ones (the
    generated detections, threshold and image_id stay), so the request reaches the model."""
    body = case.body
    if n % 2 or not isinstance(body, dict):
        return
    if case.media_type == "multipart/form-data":
        body["image"] = PNG
        if isinstance(body.get("request"), dict):
            body["request"]["camera"] = dict(images.CAMERA)
    else:
        body["image_base64"] = base64.b64encode(PNG).decode()
        body["camera"] = dict(images.CAMERA)


def fuzz(op, mode: GenerationMode, name: str, codes: Counter[int], failures: list[str], url: str) -> None:
    """EXAMPLES hypothesis examples of one operation in one generation mode."""

    @given(case=op.as_strategy(generation_mode=mode))
    @settings(max_examples=EXAMPLES, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    def run(case):
        if mode == GenerationMode.POSITIVE:
            with_real_image(case, sum(codes.values()))
        r = case.call(base_url=url, timeout=60)
        codes[r.status_code] += 1
        if r.status_code >= 500:
            failures.append(f"{name} {mode}: {r.status_code} {r.text[:200]} for {case.as_curl_command()[:300]}")

    run()


def test_the_openapi_schema_fuzzed_gives_no_server_error(real_server, figures):
    schema = schemathesis.openapi.from_url(real_server.http_url + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    per_op: dict[str, Counter[int]] = {}
    failures: list[str] = []
    for op in operations:
        name = f"{op.method.upper()} {op.path}"
        codes: Counter[int] = Counter()
        per_op[name] = codes
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            try:
                fuzz(op, mode, name, codes, failures, real_server.http_url)
            except Unsatisfiable:  # no parameters to violate: no negative examples exist
                assert mode == GenerationMode.NEGATIVE
        generated = sum(codes.values())
        if generated < EXAMPLES:  # a single possible request (no parameters): repeat it
            case = op.as_strategy().example()
            for _ in range(EXAMPLES - generated):
                r = case.call(base_url=real_server.http_url, timeout=60)
                codes[r.status_code] += 1
                if r.status_code >= 500:
                    failures.append(f"{name}: {r.status_code}")
    total = sum(sum(c.values()) for c in per_op.values())
    least = min(sum(c.values()) for c in per_op.values())
    post = {k: dict(v) for k, v in per_op.items() if k.startswith("POST")}
    ok = not failures and least >= EXAMPLES
    figures.record("schemathesis", passed=ok,
                   measured=f"{len(per_op)} operations, {total} requests (at least {least} per operation; POST "
                            f"answers by status: {post}); server errors: {len(failures)}",
                   requests=total, least_per_operation=least, server_errors=len(failures))
    assert failures == []
    assert least >= EXAMPLES
    assert any(c[200] for k, c in per_op.items() if k.startswith("POST"))  # the model was reached
