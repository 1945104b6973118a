"""Serving stored artefacts."""

from __future__ import annotations

import os

from fastapi.responses import FileResponse

from app.problems import Problem
from app.storage import StoredFileMissing, lookup


def artefact_response(services, conn, *, owner_type: str, owner_id: str, name: str, media_type: str,
                      filename: str | None = None, missing: str | None = None) -> FileResponse:
    """A FileResponse for ``owner``'s artefact ``name``.

    404 problem when there is no such artefact; :class:`app.storage.StoredFileMissing`
    (410, logged) when its row exists but the file is gone from the store. The file is
    looked at here, before any byte is sent, so a lost file is an error response rather
    than a connection reset halfway through a 200.
    """
    art = lookup(conn, owner_type=owner_type, owner_id=owner_id, name=name)
    if art is None:
        raise Problem(404, "not_found", missing or f"{owner_type} {owner_id} has no file {name!r}")
    path = services.store.path(art.relpath)
    try:
        stat_result = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        raise StoredFileMissing(art.id) from None
    return FileResponse(path, media_type=media_type, filename=filename, stat_result=stat_result,
                        headers={"ETag": f'"{art.sha256}"', "Cache-Control": "private, max-age=3600"})
