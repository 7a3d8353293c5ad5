"""The HTTP-edge and gRPC-connection settings: their checks, and each documented with its default in
service/README.md."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from service.grpc_server import server_options
from service.http_protocol import HttpLimits
from service.settings import ServiceSettings, SettingsError, load_settings

EDGE = ("header_timeout_s", "body_timeout_s", "body_min_rate_bytes_s", "max_request_line_bytes",
        "max_header_line_bytes", "max_header_bytes", "max_headers", "max_connections", "grpc_max_connections",
        "grpc_max_concurrent_streams")
README = Path(__file__).resolve().parents[2] / "service" / "README.md"


@pytest.mark.parametrize("name", EDGE)
def test_each_setting_is_in_the_readme_table_with_its_default(name):
    default = ServiceSettings.model_fields[name].default
    row = re.search(rf"^\| `PVIT6D_{name.upper()}` \| `([^`]*)` \|", README.read_text(), re.MULTILINE)
    assert row is not None, f"PVIT6D_{name.upper()} is not in the settings table of {README}"
    assert float(row.group(1)) == float(default)


def test_bdp_probing_is_off_by_default_and_documented():
    assert ServiceSettings.model_fields["grpc_bdp_probe"].default is False
    assert "| `PVIT6D_GRPC_BDP_PROBE` | `false` |" in README.read_text()
    assert dict(server_options(ServiceSettings()))["grpc.http2.bdp_probe"] == 0
    assert dict(server_options(ServiceSettings(grpc_bdp_probe=True)))["grpc.http2.bdp_probe"] == 1


def test_the_protocol_and_grpc_get_the_settings():
    s = ServiceSettings(max_headers=7, max_connections=9, header_timeout_s=2.5, grpc_max_connections=11,
                        grpc_max_concurrent_streams=13)
    limits = HttpLimits.from_settings(s)
    assert (limits.max_headers, limits.max_connections, limits.header_timeout_s) == (7, 9, 2.5)
    options = dict(server_options(s))
    assert options["grpc.max_allowed_incoming_connections"] == 11
    assert options["grpc.max_concurrent_streams"] == 13


def test_line_limits_over_the_head_limit_and_a_token_over_the_line_limit_are_refused():
    with pytest.raises(SettingsError, match=r"PVIT6D_MAX_HEADER_LINE_BYTES .* is over PVIT6D_MAX_HEADER_BYTES"):
        load_settings(max_header_line_bytes=4096, max_header_bytes=2048)
    with pytest.raises(SettingsError, match="PVIT6D_API_TOKEN makes an Authorization header line of 1022 bytes"):
        load_settings(api_token="t" * 1000, max_header_line_bytes=1000)
    assert load_settings(api_token="t" * 1000, max_header_line_bytes=1022).max_header_line_bytes == 1022
