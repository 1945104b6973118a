"""Serving stored artefacts."""

from __future__ import annotations

from fastapi.responses import FileResponse

from app.problems import Problem
from app.storage import lookup


def artefact_response(services, conn, *, owner_type: str, owner_id: str, name: str, media_type: str,
                      filename: str | None = None, missing: str | None = None) -> FileResponse:
    """A FileResponse for ``owner``'s artefact ``name`` (404 problem when absent)."""
    art = lookup(conn, owner_type=owner_type, owner_id=owner_id, name=name)
    if art is None:
        raise Problem(404, "not_found", missing or f"{owner_type} {owner_id} has no file {name!r}")
    return FileResponse(services.store.path(art.relpath), media_type=media_type, filename=filename,
                        headers={"ETag": f'"{art.sha256}"', "Cache-Control": "private, max-age=3600"})
