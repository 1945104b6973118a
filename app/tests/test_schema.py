"""Schema versioning, migrations and the per-connection SQLite settings."""

import pytest
from sqlalchemy import select, text
from sqlalchemy.exc import IntegrityError

from app.core.db import Database
from app.schema import MIGRATIONS, SCHEMA_VERSION, current_version, jobs, migrate, schema_version, segmentations


def test_fresh_database_gets_every_migration_once(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'a.db'}")
    assert migrate(db) == [m.version for m in MIGRATIONS]
    assert migrate(db) == []
    with db.read() as conn:
        assert current_version(conn) == SCHEMA_VERSION
        versions = [r.version for r in conn.execute(select(schema_version).order_by(schema_version.c.version))]
    assert versions == sorted(m.version for m in MIGRATIONS)


def test_upgrade_from_an_older_version(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'b.db'}")
    assert migrate(db, target=1) == [1]
    with db.read() as conn:
        assert current_version(conn) == 1
        indexes = {r[1] for r in conn.execute(text("PRAGMA index_list('jobs')"))}
        assert "ix_jobs_state_run_after" not in indexes
    assert migrate(db) == list(range(2, SCHEMA_VERSION + 1))
    with db.read() as conn:
        indexes = {r[1] for r in conn.execute(text("PRAGMA index_list('jobs')"))}
    assert "ix_jobs_state_run_after" in indexes


def test_v3_adds_the_particle_edge_columns_to_an_older_database(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'c.db'}")
    migrate(db, target=2)
    with db.write() as conn:  # a database made before v3 had no edge columns
        conn.execute(text("ALTER TABLE particles DROP COLUMN edge_offset_px"))
        conn.execute(text("ALTER TABLE particles DROP COLUMN edge_uncertainty_px"))
    assert migrate(db) == list(range(3, SCHEMA_VERSION + 1))
    with db.read() as conn:
        columns = {r[1] for r in conn.execute(text("PRAGMA table_info('particles')"))}
    assert {"edge_offset_px", "edge_uncertainty_px"} <= columns


def test_migrations_are_ordered_and_numbered():
    assert [m.version for m in MIGRATIONS] == list(range(1, len(MIGRATIONS) + 1))


def test_sqlite_connection_settings(db):
    if not db.is_sqlite:
        pytest.skip("SQLite pragmas")
    with db.read() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() >= 5000


def test_foreign_keys_are_enforced(db):
    with pytest.raises(IntegrityError):
        with db.write() as conn:
            conn.execute(segmentations.insert().values(
                id="seg_x", image_id="img_missing", kind="lowres", parameters={}, job_id="job_missing", created_at=0.0))


def test_write_transactions_roll_back_on_error(db):
    with pytest.raises(RuntimeError):
        with db.write() as conn:
            conn.execute(jobs.insert().values(
                id="job_a", kind="noop", state="queued", params={}, attempts=0, max_attempts=1, run_after=0.0,
                cancel_requested=False, progress=0.0, progress_seq=0, created_at=0.0, updated_at=0.0))
            raise RuntimeError("abort")
    with db.read() as conn:
        assert conn.execute(select(jobs.c.id)).first() is None
