"""What a process needs to serve requests or run jobs: settings, database, queue, store."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from sqlalchemy import text

from app.core.config import Settings
from app.core.db import Database, DatabaseFault
from app.queue import Queue
from app.schema import SCHEMA_VERSION, current_version, migrate
from app.storage import ArtefactStore, storage_problems

log = logging.getLogger("stereotwin.services")


@dataclass
class Services:
    settings: Settings
    db: Database
    queue: Queue
    store: ArtefactStore
    startup_fault: DatabaseFault | None = None

    @classmethod
    def open(cls, settings: Settings, *, run_migrations: bool = True, serve_degraded: bool = False) -> "Services":
        """Create the data directories, connect, and bring the schema up to date.

        With ``serve_degraded`` (the API) a database fault during the migration (a
        corrupted file, a server that is down) is logged and kept as ``startup_fault``
        instead of raised: the API starts, ``/healthz`` answers, ``/readyz`` and every
        route that needs the database answer 503 naming the fault. The worker keeps the
        default and exits, so its supervisor restarts it.
        """
        for d in (settings.data_dir, settings.artefact_dir, settings.checkpoint_dir, settings.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        db = Database(settings.resolved_database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
        fault = None
        if run_migrations:
            try:
                migrate(db)
            except DatabaseFault as exc:
                if not serve_degraded:
                    raise
                log.error("database fault at start, serving 503 until it is repaired: %s", exc)
                fault = exc
        return cls(
            settings=settings,
            db=db,
            queue=Queue.from_settings(db, settings),
            store=ArtefactStore(settings.artefact_dir, settings.tmp_dir),
            startup_fault=fault,
        )

    def close(self) -> None:
        self.db.dispose()


def readiness_checks(settings: Settings, db: Database) -> dict[str, str]:
    """The readiness of a process that serves or runs jobs: check name -> "ok" or the fault.

    ``database``: reachable and readable; ``schema``: at :data:`app.schema.SCHEMA_VERSION`;
    ``data_dir``: the temporary, artefact and checkpoint folders take a write and their filesystems
    have ``settings.min_free_disk_bytes`` free. Used by ``GET /readyz`` and meant for
    ``python -m worker --check``; it reports, it never raises.
    """
    checks: dict[str, str] = {}
    try:
        with db.read() as conn:
            conn.execute(text("SELECT 1"))
            version = current_version(conn)
        checks["database"] = "ok"
        checks["schema"] = "ok" if version == SCHEMA_VERSION else f"version {version}, expected {SCHEMA_VERSION}"
    except DatabaseFault as exc:
        checks["database"] = f"{exc.kind}: {exc.reason}"
        checks["schema"] = "unknown"
    except Exception as exc:  # readiness reports, it does not raise
        checks["database"] = f"unreachable: {type(exc).__name__}"
        checks["schema"] = "unknown"
    problems = storage_problems({"tmp": settings.tmp_dir, "artefacts": settings.artefact_dir,
                                 "checkpoints": settings.checkpoint_dir},
                                settings.min_free_disk_bytes)
    checks["data_dir"] = "; ".join(problems) if problems else "ok"
    return checks
