"""What a process needs to serve requests or run jobs: settings, database, queue, store."""

from __future__ import annotations

from dataclasses import dataclass

from app.core.config import Settings
from app.core.db import Database
from app.queue import Queue
from app.schema import migrate
from app.storage import ArtefactStore


@dataclass
class Services:
    settings: Settings
    db: Database
    queue: Queue
    store: ArtefactStore

    @classmethod
    def open(cls, settings: Settings, *, run_migrations: bool = True) -> "Services":
        """Create the data directories, connect, and bring the schema up to date."""
        for d in (settings.data_dir, settings.artefact_dir, settings.checkpoint_dir, settings.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        db = Database(settings.resolved_database_url)
        if run_migrations:
            migrate(db)
        return cls(
            settings=settings,
            db=db,
            queue=Queue.from_settings(db, settings),
            store=ArtefactStore(settings.artefact_dir, settings.tmp_dir),
        )

    def close(self) -> None:
        self.db.dispose()
