"""The bench tests use the small real checkpoint of the service tests."""

from tests.service.conftest import checkpoint_dir, models_dir  # noqa: F401  (shared fixtures)
