"""``python -m worker --remove-orphans HOURS``: files that no job will use again.

A job cleans up after itself when it ends (:meth:`worker.runner.Worker.run_one`: its
scratch folder after every attempt, its job folder once it succeeded, failed or was
cancelled). What a killed process leaves, or a job cancelled while it was queued, is
removed here, judged by the job's state in the database and never by a file's age alone:

* **artefact files without a row** (:meth:`app.storage.ArtefactStore.orphans`), except
  those a running attempt has announced in its scratch folder
  (:data:`worker.runner.STORED_MANIFEST`: ids are written there before the file exists)
  and those that got their row while this ran;
* **scratch folders** ``<tmp>/job-<id>-<attempt>`` unless that attempt is running;
* **job folders** ``<checkpoints>/<id>`` (fit checkpoints, kept twins) unless the job is
  queued or running (a released or retried job resumes from them);
* **other temporary files** in ``<tmp>`` (uploads of a killed API, health-check probes).

Everything must in addition be older than ``HOURS`` (newest modification in a folder):
the database is read after the folders are listed, and the age covers a job that is
claimed in between (``HOURS`` = 0 is safe only while no worker runs).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

from sqlalchemy import select

from app.queue import JobState
from app.schema import artefacts
from worker.runner import STORED_MANIFEST

log = logging.getLogger("stereotwin.worker")


def _newest_mtime(path: Path) -> float:
    """Latest modification time of ``path`` or anything below it."""
    newest = path.lstat().st_mtime
    if path.is_dir():
        for root, dirs, files in os.walk(path):
            for name in dirs + files:
                try:
                    newest = max(newest, os.lstat(os.path.join(root, name)).st_mtime)
                except FileNotFoundError:
                    continue
    return newest


def _scratch_key(name: str) -> tuple[str, int] | None:
    """``(job_id, attempt)`` of a scratch folder name ``job-<id>-<attempt>``, else None."""
    if not name.startswith("job-"):
        return None
    job_id, _, attempt = name[4:].rpartition("-")
    return (job_id, int(attempt)) if job_id and attempt.isdigit() else None


def _announced_ids(scratch: Path) -> set[str]:
    try:
        return set((scratch / STORED_MANIFEST).read_text().split())
    except OSError:
        return set()


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_orphans(services, older_than_s: float) -> list[Path]:
    """Remove what no queued or running job will use (see the module docstring).

    Parameters
    ----------
    services : app.services.Services
    older_than_s : float
        Minimum age in seconds of anything removed.

    Returns
    -------
    list of Path
        What was removed (files and folders), sorted.
    """
    settings, store, queue = services.settings, services.store, services.queue
    cutoff = time.time() - older_than_s
    # 1. list first ...
    with services.db.read() as conn:
        orphan_files = store.orphans(conn, older_than_s=older_than_s)
    tmp_entries = sorted(settings.tmp_dir.iterdir()) if settings.tmp_dir.is_dir() else []
    job_dirs = sorted(p for p in settings.checkpoint_dir.iterdir() if p.is_dir()) \
        if settings.checkpoint_dir.is_dir() else []
    # 2. ... then read the jobs' states, and the ids that running attempts announced
    unfinished = queue.unfinished_jobs()
    running = {(job_id, attempts) for job_id, (state, attempts) in unfinished.items() if state == JobState.running}
    announced: set[str] = set()
    for entry in tmp_entries:
        if _scratch_key(entry.name) in running:
            announced |= _announced_ids(entry)
    # 3. files that got their row meanwhile are not orphans
    with services.db.read() as conn:
        known = {r.relpath for r in conn.execute(select(artefacts.c.relpath))}
    doomed = [p for p in orphan_files
              if p.name.split(".", 1)[0] not in announced and p.relative_to(store.root).as_posix() not in known]
    for entry in tmp_entries:
        key = _scratch_key(entry.name)
        if key in running:
            continue
        if key is None and entry.is_dir():
            continue  # not ours
        if _newest_mtime(entry) <= cutoff:
            doomed.append(entry)
    doomed += [d for d in job_dirs if d.name not in unfinished and _newest_mtime(d) <= cutoff]
    for path in doomed:
        _remove(path)
        log.info("removed %s", path)
    return sorted(doomed)
