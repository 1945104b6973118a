"""The database engine: one place that knows the dialects.

SQLite (the embedded default) runs in WAL mode with a busy timeout and foreign keys,
set on every new connection by an event listener. Python's ``sqlite3`` driver would
open transactions lazily on the first write, which turns concurrent
read-then-write transactions into ``database is locked`` errors; instead the driver
runs in autocommit mode and this module emits ``BEGIN`` itself: ``BEGIN IMMEDIATE``
for write transactions (the write lock is taken up front and waits out the busy
timeout), plain ``BEGIN`` (deferred) for reads, which never block in WAL mode.

On PostgreSQL the same code runs unchanged; :meth:`Database.write` is an ordinary
transaction and row locking is done by the queue's ``FOR UPDATE SKIP LOCKED``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import SimpleNamespace

from sqlalchemy import JSON, Boolean, Connection, Engine, Select, create_engine, event

SQLITE_BUSY_TIMEOUT_MS = 10_000


def make_engine(url: str, *, echo: bool = False) -> Engine:
    """Create an engine with the per-connection settings of its dialect."""
    if url.startswith("sqlite"):
        is_memory = url in ("sqlite://", "sqlite:///:memory:")
        kwargs: dict = {"connect_args": {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}}
        if not is_memory:
            # Pool sized for the API's thread pool; SQLite connections are cheap.
            kwargs.update(pool_size=20, max_overflow=40, pool_timeout=30)
        engine = create_engine(url, echo=echo, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_connect(dbapi_connection, _record) -> None:
            dbapi_connection.isolation_level = None  # we emit BEGIN ourselves
            cur = dbapi_connection.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn: Connection) -> None:
            if conn.get_execution_options().get("stereotwin_write"):
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            else:
                conn.exec_driver_sql("BEGIN")

        return engine
    return create_engine(url, echo=echo, pool_pre_ping=True, pool_size=10, max_overflow=20)


class Database:
    """Connection factory with explicit read and write transactions.

    Parameters
    ----------
    url : str
        SQLAlchemy database URL.
    """

    def __init__(self, url: str, *, echo: bool = False) -> None:
        self.url = url
        self.engine = make_engine(url, echo=echo)
        self.dialect = self.engine.dialect.name
        self._write_engine = self.engine.execution_options(stereotwin_write=True)
        self._fast_statements: dict[str, tuple] = {}

    @property
    def is_sqlite(self) -> bool:
        return self.dialect == "sqlite"

    @contextmanager
    def read(self) -> Iterator[Connection]:
        """A read transaction (a consistent snapshot), rolled back at the end."""
        with self.engine.connect() as conn:
            with conn.begin():
                yield conn

    @contextmanager
    def write(self) -> Iterator[Connection]:
        """A write transaction: committed on success, rolled back on any exception."""
        with self._write_engine.connect() as conn:
            with conn.begin():
                yield conn

    def fetch_one_fast(self, key: str, build: Callable[[], Select], params: dict) -> SimpleNamespace | None:
        """One row of a single-statement read on a raw DBAPI connection, or None.

        For the hottest polling route only: the statement is built once, compiled for
        this dialect and cached under ``key``; the read runs without an explicit
        transaction (a single SELECT is atomic on its own) and skips SQLAlchemy's
        result machinery, about ten times faster than :meth:`read`. JSON columns are
        decoded and booleans normalised as the ORM types would.
        """
        entry = self._fast_statements.get(key)
        if entry is None:
            stmt = build()
            compiled = stmt.compile(dialect=self.engine.dialect)
            order = list(compiled.positiontup) if self.engine.dialect.positional else None
            cols = list(stmt.selected_columns)
            json_cols = {c.name for c in cols if isinstance(c.type, JSON)}
            bool_cols = {c.name for c in cols if isinstance(c.type, Boolean)}
            entry = (str(compiled), order, json_cols, bool_cols)
            self._fast_statements[key] = entry
        sql, order, json_cols, bool_cols = entry
        args = tuple(params[name] for name in order) if order is not None else params
        raw = self.engine.raw_connection()
        try:
            cur = raw.cursor()
            cur.execute(sql, args)
            row = cur.fetchone()
            names = [d[0] for d in cur.description]
            cur.close()
        finally:
            raw.close()
        if row is None:
            return None
        out = dict(zip(names, row))
        for name in json_cols:
            if isinstance(out[name], (str, bytes)):
                out[name] = json.loads(out[name])
        for name in bool_cols:
            if out[name] is not None:
                out[name] = bool(out[name])
        return SimpleNamespace(**out)

    def dispose(self) -> None:
        self.engine.dispose()
