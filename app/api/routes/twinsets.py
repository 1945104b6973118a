"""Twin sets: descriptors (JSON, CSV), histograms, figures and one GLB mesh per twin."""

from __future__ import annotations

import csv
import io
import re

from fastapi import APIRouter, Response

from app import crud
from app.api.deps import ServicesDep, SessionDep
from app.api.files import artefact_response
from app.problems import Problem
from app.schemas.twinsets import DESCRIPTOR_FIELDS, TwinSetPublic

router = APIRouter(prefix="/twinsets", tags=["twinsets"])

_FIGURE_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _require_done(conn, ts_id: str):
    row = crud.require_twinset(conn, ts_id)
    crud.require_succeeded(conn, row, "twinset_not_done", f"twin set {ts_id}", "its results appear once it has succeeded")
    return row


@router.get("/{twinset_id}", response_model=TwinSetPublic)
def get_twinset(conn: SessionDep, twinset_id: str):
    return crud.twinset_public(conn, crud.require_twinset(conn, twinset_id))


@router.get("/{twinset_id}/descriptors.json", summary="One record per twin (3D and 2D descriptors, nm)")
def get_descriptors_json(conn: SessionDep, twinset_id: str):
    _require_done(conn, twinset_id)
    records = crud.twin_records(conn, twinset_id)
    return {"fields": list(DESCRIPTOR_FIELDS), "data": [{k: r.get(k) for k in DESCRIPTOR_FIELDS} for r in records],
            "count": len(records)}


@router.get("/{twinset_id}/descriptors.csv", response_class=Response, summary="The descriptors as CSV")
def get_descriptors_csv(conn: SessionDep, twinset_id: str):
    _require_done(conn, twinset_id)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(DESCRIPTOR_FIELDS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in crud.twin_records(conn, twinset_id):
        writer.writerow({k: r.get(k) for k in DESCRIPTOR_FIELDS})
    return Response(buf.getvalue(), media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{twinset_id}-descriptors.csv"'})


@router.get("/{twinset_id}/histograms.json", summary="Histograms of the descriptors (twins vs measured)")
def get_histograms(conn: SessionDep, twinset_id: str):
    row = _require_done(conn, twinset_id)
    return row.histograms or {}


@router.get("/{twinset_id}/figures/{name}.png", response_class=Response, summary="A comparison figure")
def get_figure(services: ServicesDep, conn: SessionDep, twinset_id: str, name: str):
    _require_done(conn, twinset_id)
    if not _FIGURE_NAME.match(name):
        raise Problem(404, "not_found", f"no figure named {name!r}")
    return artefact_response(services, conn, owner_type="twinset", owner_id=twinset_id, name=f"figure-{name}.png",
                             media_type="image/png", missing=f"twin set {twinset_id} has no figure {name!r}; "
                             f"see 'figures' in GET /api/v1/twinsets/{twinset_id}")


@router.get("/{twinset_id}/twins/{index}.glb", response_class=Response, summary="The twin's surface mesh (glTF binary)")
def get_twin_glb(services: ServicesDep, conn: SessionDep, twinset_id: str, index: int):
    row = _require_done(conn, twinset_id)
    if not 0 <= index < row.count:
        raise Problem(404, "not_found", f"twin set {twinset_id} has twins 0..{row.count - 1}; no twin {index}")
    return artefact_response(services, conn, owner_type="twinset", owner_id=twinset_id, name=f"twin-{index}.glb",
                             media_type="model/gltf-binary", filename=f"{twinset_id}-twin-{index}.glb")
