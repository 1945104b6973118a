"""Artefact files under ``<data_dir>/artefacts``, named by server-made ids.

A file is written to a temporary name in the same directory tree, fsynced, renamed
into place (atomic on POSIX) and its directory fsynced, so a crash leaves either the
whole file or no file under its final name. The SHA-256 is computed while writing and
stored in the ``artefacts`` row. Client file names never become paths.

Rows are inserted by :func:`record` inside the caller's transaction; a file whose
transaction never committed (a killed worker, a stale lease) is an orphan without a
row, which :meth:`ArtefactStore.orphans` lists and :meth:`ArtefactStore.remove_orphans`
deletes once old enough (``python -m worker --remove-orphans HOURS``).

A write the filesystem refuses (full: ENOSPC/EDQUOT; read-only: EROFS/EACCES/EPERM)
removes its temporary file and raises :class:`StorageFault`, whose message names the
fault but no path; a row pointing at a file that is gone gives :class:`StoredFileMissing`.
:func:`storage_problems` is the readiness check (writable, free space above a floor).
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Connection, select

from app.schema import artefacts

_SAFE_SUFFIX = re.compile(r"^\.[a-z0-9]{1,10}$")

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
READ_ONLY_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


class StorageFault(OSError):
    """The filesystem refused a write: it is full or read-only (an ``OSError`` still).

    Parameters
    ----------
    code : int
        The ``errno`` of the refused write (``ENOSPC``, ``EDQUOT``, ``EROFS``, ...).
    what : str
        What was being written ("an artefact", "an upload"); never a path.
    """

    def __init__(self, code: int, what: str) -> None:
        self.full = code in FULL_ERRNOS
        state = "full" if self.full else "not writable"
        super().__init__(code, f"the data directory is {state} ({errno.errorcode.get(code, code)}) "
                               f"while writing {what}")


class StoredFileMissing(LookupError):
    """A stored file has a row but is gone from the store (deleted, lost, unmounted)."""

    def __init__(self, artefact_id: str) -> None:
        self.artefact_id = artefact_id
        super().__init__(f"the stored file of artefact {artefact_id} is missing from the store")


def storage_fault(exc: BaseException, what: str = "a file") -> StorageFault | None:
    """The :class:`StorageFault` an ``OSError`` stands for (full or read-only), or None."""
    if isinstance(exc, StorageFault):
        return exc
    if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS | READ_ONLY_ERRNOS:
        return StorageFault(exc.errno, what)
    return None


@contextmanager
def refused_writes_as_fault(what: str) -> Iterator[None]:
    """Re-raise a full or read-only filesystem inside the block as :class:`StorageFault`."""
    try:
        yield
    except OSError as exc:
        fault = storage_fault(exc, what)
        if fault is None or fault is exc:
            raise
        raise fault from exc


@dataclass(frozen=True)
class StoredFile:
    """A file placed in the store: where (relative to the store root) and its digest."""

    artefact_id: str
    relpath: str
    sha256: str
    size_bytes: int


def new_id(prefix: str) -> str:
    """A fresh server id such as ``img_3f2a...`` (prefix + 32 hex digits)."""
    return f"{prefix}_{uuid.uuid4().hex}"


def sanitize_display_name(name: str | None, *, max_len: int = 120) -> str:
    """A client file name reduced to a harmless display string (never used as a path)."""
    if not name:
        return "upload"
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    base = re.sub(r"[^A-Za-z0-9._ ()+-]", "_", base).strip(" .") or "upload"
    return base[:max_len]


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ArtefactStore:
    """Files by id under ``root`` (``<data_dir>/artefacts``)."""

    def __init__(self, root: Path, tmp_dir: Path | None = None) -> None:
        self.root = Path(root).resolve()
        self.tmp_dir = Path(tmp_dir).resolve() if tmp_dir else self.root / ".tmp"
        self.root.mkdir(parents=True, exist_ok=True)
        self.tmp_dir.mkdir(parents=True, exist_ok=True)

    def path(self, relpath: str) -> Path:
        """Absolute path of a stored file; refuses anything outside the store."""
        p = (self.root / relpath).resolve()
        if self.root not in p.parents:
            raise ValueError(f"artefact path {relpath!r} leaves the store")
        return p

    def temp_file(self, suffix: str = ""):
        """A named temporary file on the store's filesystem (for streaming uploads)."""
        with refused_writes_as_fault("an upload"):
            return tempfile.NamedTemporaryFile(dir=self.tmp_dir, suffix=suffix, delete=False)

    def _final(self, artefact_id: str, suffix: str) -> tuple[str, Path]:
        if suffix and not _SAFE_SUFFIX.match(suffix):
            raise ValueError(f"bad artefact suffix {suffix!r}")
        relpath = f"{artefact_id[-2:]}/{artefact_id}{suffix}"
        final = self.root / relpath
        final.parent.mkdir(parents=True, exist_ok=True)
        return relpath, final

    def put_bytes(self, data: bytes, *, suffix: str = "", artefact_id: str | None = None) -> StoredFile:
        """Store ``data`` atomically; return its location and SHA-256."""
        return self.put_chunks([data], suffix=suffix, artefact_id=artefact_id)

    def put_chunks(self, chunks: Iterable[bytes], *, suffix: str = "", artefact_id: str | None = None) -> StoredFile:
        """Store the concatenated ``chunks`` atomically (temporary name, fsync, rename).

        Raises
        ------
        StorageFault
            The filesystem is full or read-only; the temporary file is removed.
        """
        artefact_id = artefact_id or new_id("art")
        with refused_writes_as_fault("an artefact"):
            relpath, final = self._final(artefact_id, suffix)
            digest, size = hashlib.sha256(), 0
            fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=".tmp-", suffix=suffix)
            try:
                with os.fdopen(fd, "wb") as fh:
                    for chunk in chunks:
                        digest.update(chunk)
                        size += len(chunk)
                        fh.write(chunk)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, final)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            _fsync_dir(final.parent)
        return StoredFile(artefact_id, relpath, digest.hexdigest(), size)

    def put_file(self, source: Path, *, suffix: str = "", artefact_id: str | None = None, move: bool = False) -> StoredFile:
        """Store a copy of ``source`` (or move it, when it lies on the same filesystem).

        A move across filesystems falls back to an atomic copy (:meth:`put_chunks`)
        and then removes ``source``; a failed copy leaves ``source`` in place.
        """
        source = Path(source)
        artefact_id = artefact_id or new_id("art")
        if move:
            with refused_writes_as_fault("an artefact"):
                relpath, final = self._final(artefact_id, suffix)
                digest, size = hashlib.sha256(), 0
                with open(source, "rb") as fh:
                    for chunk in iter(lambda: fh.read(1 << 20), b""):
                        digest.update(chunk)
                        size += len(chunk)
                    os.fsync(fh.fileno())
                try:
                    os.replace(source, final)
                except OSError as exc:
                    if exc.errno != errno.EXDEV:
                        raise
                else:
                    _fsync_dir(final.parent)
                    return StoredFile(artefact_id, relpath, digest.hexdigest(), size)
        with open(source, "rb") as fh:
            stored = self.put_chunks(iter(lambda: fh.read(1 << 20), b""), suffix=suffix, artefact_id=artefact_id)
        if move:
            source.unlink(missing_ok=True)
        return stored

    def adopt_file(self, source: Path, *, sha256: str, size_bytes: int, suffix: str = "",
                   artefact_id: str | None = None) -> StoredFile:
        """Rename ``source``, a file the caller wrote, fsynced and hashed in :attr:`tmp_dir`, into the store.

        No second read or write (uploads, ``app.api.uploads``); across filesystems it
        falls back to :meth:`put_file`'s copy.
        """
        artefact_id = artefact_id or new_id("art")
        with refused_writes_as_fault("an artefact"):
            relpath, final = self._final(artefact_id, suffix)
            try:
                os.replace(source, final)
            except OSError as exc:
                if exc.errno != errno.EXDEV:
                    raise
                return self.put_file(source, suffix=suffix, artefact_id=artefact_id, move=True)
            _fsync_dir(final.parent)
        return StoredFile(artefact_id, relpath, sha256, size_bytes)

    def existing_path(self, relpath: str, artefact_id: str) -> Path:
        """:meth:`path` of a file that must exist; :class:`StoredFileMissing` if it does not."""
        p = self.path(relpath)
        if not p.is_file():
            raise StoredFileMissing(artefact_id)
        return p

    def delete(self, relpath: str) -> None:
        self.path(relpath).unlink(missing_ok=True)

    def orphans(self, conn: Connection, *, older_than_s: float = 0.0) -> list[Path]:
        """Files in the store without an ``artefacts`` row (left by uncommitted writes),
        last modified more than ``older_than_s`` ago (a running job's files are young)."""
        known = {r.relpath for r in conn.execute(select(artefacts.c.relpath))}
        cutoff = time.time() - older_than_s
        out = []
        for p in self.root.rglob("*"):
            if p.is_file() and self.tmp_dir not in p.parents and p.relative_to(self.root).as_posix() not in known \
                    and p.stat().st_mtime <= cutoff:
                out.append(p)
        return sorted(out)

    def remove_orphans(self, conn: Connection, *, older_than_s: float = 24 * 3600.0) -> list[Path]:
        """Delete :meth:`orphans` older than ``older_than_s`` (default one day); return them."""
        removed = self.orphans(conn, older_than_s=older_than_s)
        for p in removed:
            p.unlink(missing_ok=True)
        return removed


def storage_problems(folders: dict[str, Path], min_free_bytes: int) -> list[str]:
    """What keeps ``folders`` (name -> directory) from taking writes; empty when all is well.

    Each folder must take a small file (created, written, fsynced, removed) and its
    filesystem must have at least ``min_free_bytes`` free for unprivileged users.
    """
    problems = []
    for name, folder in folders.items():
        try:
            fd, probe = tempfile.mkstemp(dir=folder, prefix=".ready-")
            try:
                os.write(fd, b"ok")
                os.fsync(fd)
            finally:
                os.close(fd)
                os.unlink(probe)
        except OSError as exc:
            problems.append(f"{name} not writable ({errno.errorcode.get(exc.errno, exc.strerror)})")
            continue
        free = shutil.disk_usage(folder).free
        if free < min_free_bytes:
            problems.append(f"{name} low on space ({free / 2**20:.1f} MiB free, "
                            f"floor {min_free_bytes / 2**20:.1f} MiB)")
    return problems


def record(conn: Connection, stored: StoredFile, *, owner_type: str, owner_id: str, name: str, media_type: str) -> None:
    """Insert the row of a stored file (inside the caller's transaction)."""
    conn.execute(
        artefacts.insert().values(
            id=stored.artefact_id, owner_type=owner_type, owner_id=owner_id, name=name,
            relpath=stored.relpath, media_type=media_type, sha256=stored.sha256,
            size_bytes=stored.size_bytes, created_at=time.time(),
        )
    )


def lookup(conn: Connection, *, owner_type: str, owner_id: str, name: str):
    """The artefact row of ``owner``'s file ``name``, or None."""
    return conn.execute(
        select(artefacts).where(
            artefacts.c.owner_type == owner_type, artefacts.c.owner_id == owner_id, artefacts.c.name == name
        )
    ).first()


def list_for(conn: Connection, *, owner_type: str, owner_id: str):
    return conn.execute(
        select(artefacts).where(artefacts.c.owner_type == owner_type, artefacts.c.owner_id == owner_id)
        .order_by(artefacts.c.name)
    ).all()
