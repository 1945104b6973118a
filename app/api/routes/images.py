"""Images: upload (validated by stereotwin.intake), probe, list, fetch, thumbnail."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from app import crud
from app.api.deps import ServicesDep, SessionDep
from app.api.files import artefact_response
from app.api.uploads import receive_upload, thumbnail_png
from app.schema import images
from app.schemas.common import Page
from app.schemas.images import ImageKind, ImagePublic, ImageProbe
from app.storage import new_id, record, sanitize_display_name

router = APIRouter(prefix="/images", tags=["images"])

UPLOAD_PATHS = ("/api/v1/images", "/api/v1/images/probe")


def _read_image(path, pixel_size_nm, max_pixels):
    from stereotwin import intake

    if pixel_size_nm is not None:
        pixel_size_nm = intake.validate_pixel_size_nm(pixel_size_nm)
    return intake.read_image(str(path), pixel_size_nm=pixel_size_nm, max_pixels=max_pixels)


def _probe_image(path, max_pixels):
    from stereotwin import intake

    return intake.probe_image(str(path), max_pixels=max_pixels)


@router.post("/probe", response_model=ImageProbe, summary="Read an image's header without storing it")
async def probe_image(services: ServicesDep, file: Annotated[UploadFile, File()]):
    received = await receive_upload(file, services.store, services.settings.max_upload_bytes)
    try:
        info = await run_in_threadpool(_probe_image, received.path, services.settings.max_image_pixels)
    finally:
        received.discard()
    return {
        "format": info.format, "width": info.width, "height": info.height, "dtype": str(info.dtype),
        "metadata_pixel_size_nm": info.metadata_pixel_size_nm, "size_bytes": received.size_bytes,
        "sha256": received.sha256,
    }


@router.post("", status_code=201, response_model=ImagePublic, summary="Upload a TEM image")
async def upload_image(
    services: ServicesDep,
    file: Annotated[UploadFile, File(description="TIFF, MRC, DM3/DM4, PNG, ... (see stereotwin.intake)")],
    kind: Annotated[ImageKind, Form(description="lowres: a field of particles; highres: one particle")],
    pixel_size_nm: Annotated[float | None, Form(description="Overrides the pixel size in the file's metadata")] = None,
):
    display_name = sanitize_display_name(file.filename)
    received = await receive_upload(file, services.store, services.settings.max_upload_bytes)
    try:
        image = await run_in_threadpool(_read_image, received.path, pixel_size_nm, services.settings.max_image_pixels)
        thumb = await run_in_threadpool(thumbnail_png, image.data)
    except BaseException:
        received.discard()
        raise
    image_id = new_id("img")
    info = image.info
    stored = services.store.put_file(received.path, suffix=crud.suffix_for_format(info.format), move=True)
    stored_thumb = services.store.put_bytes(thumb, suffix=".png")

    def write():
        with services.db.write() as conn:
            conn.execute(images.insert().values(
                id=image_id, kind=kind, display_name=display_name, format=str(info.format),
                width=int(info.width), height=int(info.height), dtype=str(info.dtype),
                pixel_size_nm=float(image.pixel_size_nm), pixel_size_source=str(image.pixel_size_source),
                metadata_pixel_size_nm=(None if info.metadata_pixel_size_nm is None else float(info.metadata_pixel_size_nm)),
                sha256=stored.sha256, size_bytes=stored.size_bytes, created_at=crud.now(),
            ))
            record(conn, stored, owner_type="image", owner_id=image_id, name="original",
                   media_type="application/octet-stream")
            record(conn, stored_thumb, owner_type="image", owner_id=image_id, name="thumbnail.png",
                   media_type="image/png")
            return crud.image_public(crud.get_image(conn, image_id))

    try:
        return await run_in_threadpool(write)
    except BaseException:
        services.store.delete(stored.relpath)
        services.store.delete(stored_thumb.relpath)
        raise


@router.get("", response_model=Page[ImagePublic])
def list_images(
    conn: SessionDep,
    kind: ImageKind | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
):
    rows, count = crud.list_rows(conn, images, limit=limit, offset=offset,
                                 where=None if kind is None else images.c.kind == kind)
    return {"data": [crud.image_public(r) for r in rows], "count": count}


@router.get("/{image_id}", response_model=ImagePublic)
def get_image(conn: SessionDep, image_id: str):
    return crud.image_public(crud.require_image(conn, image_id))


@router.get("/{image_id}/file", response_class=Response, summary="The original file as uploaded")
def get_image_file(services: ServicesDep, conn: SessionDep, image_id: str):
    row = crud.require_image(conn, image_id)
    return artefact_response(services, conn, owner_type="image", owner_id=image_id, name="original",
                             media_type="application/octet-stream", filename=row.display_name)


@router.get("/{image_id}/thumbnail.png", response_class=Response, summary="A PNG preview (at most 256 px)")
def get_image_thumbnail(services: ServicesDep, conn: SessionDep, image_id: str):
    crud.require_image(conn, image_id)
    return artefact_response(services, conn, owner_type="image", owner_id=image_id, name="thumbnail.png",
                             media_type="image/png")
