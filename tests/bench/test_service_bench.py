"""The pieces of the service benchmark: the load generator's loops and statistics against a stub-engine
server, and the BENCHMARKS.md section writer (only its own section is replaced)."""

from __future__ import annotations

import asyncio
import time

import pytest

from bench.load_generator import (
    OK,
    GrpcTarget,
    HttpTarget,
    Outcome,
    classify_http,
    closed_loop,
    make_payloads,
    open_loop,
    percentile,
    summarize,
)
from bench.md_section import replace_section
from bench.model import MODEL_BEGIN, MODEL_END
from bench.service import metric_sums
from bench.service_report import BEGIN, END, write_md
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator


def test_percentile_and_summary_count_the_window():
    assert percentile([], 50) != percentile([], 50)  # NaN
    assert percentile([5, 1, 3, 2, 4], 50) == 3 and percentile(list(range(1, 101)), 99) == 99
    outs = [Outcome(start=t, end=t + 0.1, status=OK, rois=2, sent=t) for t in (0.5, 1.0, 1.5, 2.0, 2.95)]
    outs.append(Outcome(start=1.2, end=1.21, status="overloaded", rois=3, sent=1.2))
    s = summarize(outs, 1.0, 3.0)
    assert s.requests == 5 and s.ok == 4  # started in the window
    assert s.rois_per_s == pytest.approx(2 * 3 / 2.0)  # ended in the window: 1.1, 1.6, 2.1 (3.05 is out)
    assert s.statuses == {"ok": 4, "overloaded": 1}
    assert s.rejected_p99_ms == pytest.approx(10.0)


def test_classify_http():
    assert classify_http(200, b"{}") == OK
    assert classify_http(503, b'{"error": {"code": "overloaded", "message": "x"}}') == "overloaded"
    assert classify_http(500, b"Internal Server Error") == "http_500"


def test_payloads_carry_the_same_request_over_both_protocols():
    import json

    from pvit6d.grpc_stubs import load_contract

    payloads = make_payloads((1, 2), n=10, seed=0, width=64, height=48, max_rois=8, n_images=2)
    assert all(1 <= p.rois <= 8 for p in payloads)
    for p in payloads:
        body = json.loads(p.rest_body)
        msg = load_contract().EstimatePosesRequest.FromString(p.grpc_body)
        assert len(body["detections"]) == len(msg.detections) == p.rois
        assert [list(d.bbox) for d in msg.detections] == [d["bbox"] for d in body["detections"]]
        for d in body["detections"]:
            x, y, w, h = d["bbox"]
            assert x >= 0 and x + w <= 64 and y >= 0 and y + h <= 48


def test_closed_and_open_loops_against_a_stub_server(checkpoint_dir):
    srv = ServerThread(server_settings(checkpoint_dir, max_batch_rois=8, max_wait_ms=2.0, max_queue_rois=64,
                                       max_detections=8),
                       load=lambda: StubEstimator(service_time_s=0.002)).start()
    payloads = make_payloads((1, 2), n=16, seed=1, width=64, height=48, max_rois=4, n_images=2)
    try:
        async def go():
            closed_rest = await closed_loop(HttpTarget("127.0.0.1", srv.app.http_port), payloads, 4, 1.0)
            rpc = GrpcTarget(srv.grpc_target)
            closed_grpc = await closed_loop(rpc, payloads, 4, 1.0)
            t0 = time.monotonic()
            opened = await open_loop(rpc, payloads, rate_rps=40.0, duration_s=2.0, seed=3)
            await rpc.close()
            return closed_rest, closed_grpc, opened, t0

        closed_rest, closed_grpc, opened, t0 = asyncio.run(go())
    finally:
        srv.stop()
    for outs in (closed_rest, closed_grpc, opened):
        assert outs and {o.status for o in outs} == {OK}
    assert 40 <= len(opened) <= 120  # Poisson, 80 expected
    assert all(o.start >= t0 and o.end >= o.sent >= o.start for o in opened)
    s = summarize(closed_rest, min(o.start for o in closed_rest), max(o.end for o in closed_rest))
    assert s.rois_per_s > 0 and s.p50_ms > 0


def test_sections_replace_only_their_own_block(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    write_md(md, "first\n")
    replace_section(md, MODEL_BEGIN, MODEL_END, "model figures\n")
    text = md.read_text()
    assert text.startswith("# Benchmarks\n") and f"{BEGIN}\nfirst\n{END}" in text
    md.write_text(text + "\ntrailer\n")
    write_md(md, "second\n")
    replace_section(md, MODEL_BEGIN, MODEL_END, "new model figures")
    text = md.read_text()
    assert "trailer" in text and "first" not in text and f"{MODEL_BEGIN}\nnew model figures\n{MODEL_END}" in text
    assert text.count(BEGIN) == 1 and f"{BEGIN}\nsecond\n{END}" in text and text.count(MODEL_BEGIN) == 1


def test_metric_sums_reads_the_service_histograms():
    text = "\n".join([
        '# HELP x', 'pvit6d_batch_size_rois_sum 40.0', 'pvit6d_batch_size_rois_count 5.0',
        'pvit6d_stage_duration_seconds_sum{stage="decode"} 0.5',
        'pvit6d_stage_duration_seconds_count{stage="decode"} 10.0',
        'pvit6d_engine_rois_total 40.0', 'pvit6d_queue_rois 3.0'])
    got = metric_sums(text)
    assert got["pvit6d_batch_size_rois_sum"] == 40.0 and got["pvit6d_stage_duration_seconds_sum:decode"] == 0.5
    assert got["pvit6d_engine_rois_total"] == 40.0 and "pvit6d_queue_rois" not in got
