"""Fixtures of the app tests: a migrated database per test, on every configured backend.

SQLite always runs; set ``STEREOTWIN_TEST_POSTGRES_URL`` (an empty database the tests
may fill) to run the same suites on PostgreSQL too.
"""

import os

import pytest

from app.core.db import Database
from app.schema import metadata, migrate, schema_version

_BACKENDS = ["sqlite"] + (["postgresql"] if os.environ.get("STEREOTWIN_TEST_POSTGRES_URL") else [])


class FakeClock:
    """A settable clock, so lease expiry and backoff are tested without sleeping."""

    def __init__(self, start: float = 1_800_000_000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture(params=_BACKENDS)
def db(request, tmp_path):
    if request.param == "sqlite":
        database = Database(f"sqlite:///{tmp_path / 'test.db'}")
    else:
        database = Database(os.environ["STEREOTWIN_TEST_POSTGRES_URL"])
        with database.write() as conn:
            metadata.drop_all(conn)
            schema_version.drop(conn, checkfirst=True)
    migrate(database)
    yield database
    database.dispose()


@pytest.fixture
def clock():
    return FakeClock()
