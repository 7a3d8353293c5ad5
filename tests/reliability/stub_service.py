"""`python -m tests.reliability.stub_service`: the real server process (settings from PVIT6D_*, signal
handling, graceful stop: service.app.run) on the stub estimator of tests/service/stub_estimator.py.

For the reliability checks whose figures depend on timing (overload, signals): the engine's service
time is fixed by STUB_SERVICE_TIME_S (per batch) + STUB_PER_ROI_S (per RoI), so the capacity is
known and the server runs in its own process, apart from the load generator.
"""

from __future__ import annotations

import logging
import os
import sys

from service.__main__ import configure_logging
from service.app import run
from service.settings import SettingsError, load_settings
from tests.service.stub_estimator import StubEstimator


def main() -> int:
    try:
        settings = load_settings()
    except SettingsError as exc:
        print(f"stub service: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    service_time = float(os.environ.get("STUB_SERVICE_TIME_S", "0"))
    per_roi = float(os.environ.get("STUB_PER_ROI_S", "0"))
    logging.getLogger("pvit6d.service").info("stub estimator: %.4f s per batch + %.4f s per RoI", service_time,
                                             per_roi)
    return run(settings, load=lambda: StubEstimator(service_time_s=service_time, per_roi_s=per_roi))


if __name__ == "__main__":
    sys.exit(main())
