"""``segmentation`` jobs: segment a stored image and describe its particles.

Low resolution: :func:`stereotwin.segmentation.segment_lowres`, the radius function
of every particle (:func:`stereotwin.radial.radius_functions`, base resolution, kept
as ``radial.npz`` for the fit), its kappa = 128 resampling in nm and the 2D
descriptors in nm (:func:`stereotwin.descriptors2d.describe_nm`), and the overlay PNG.
Radius functions are computed for rejected particles too, so that a person can
include one later without a new segmentation.

High resolution: :func:`stereotwin.segmentation.segment_highres` (the main particle's
mask, kept as ``mask.npz`` for the packing calibration) and
:func:`stereotwin.outline.analyse_outline` (``r_sphere_nm`` and the roughness
``gamma_O``).
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, update

from app import crud
from app.schema import particles, segmentations
from stereotwin.jsonable import to_jsonable
from worker.handlers.common import load_artefact_path, npz_bytes, provenance, record_all
from worker.runner import JobContext, JobOutcome

KAPPA_PUBLIC = 128


def run(ctx: JobContext) -> JobOutcome:
    from stereotwin import descriptors2d, intake, outline, radial
    from stereotwin import segmentation as seglib

    seg_id = ctx.params["segmentation_id"]
    with ctx.services.db.read() as conn:
        seg = crud.get_segmentation(conn, seg_id)
        image = crud.get_image(conn, seg.image_id)
        path, _ = load_artefact_path(ctx, conn, "image", image.id, "original")
    ctx.progress(0.05, "reading the image", force=True)
    tem = intake.read_image(str(path), pixel_size_nm=image.pixel_size_nm, max_pixels=ctx.settings.max_image_pixels)
    px = float(image.pixel_size_nm)
    ctx.check()
    ctx.progress(0.15, f"segmenting ({seg.kind})", force=True)
    params = dict(seg.parameters or {})
    summary: dict = {"kind": seg.kind, "pixel_size_nm": px}
    r_sphere_nm = gamma = None
    files = []
    if seg.kind == "lowres":
        result = seglib.segment_lowres(tem.data, px, **params)
    else:
        mask, result = seglib.segment_highres(tem.data, px, **params)
        ctx.check()
        ctx.progress(0.5, "analysing the outline", force=True)
        analysis = outline.analyse_outline(mask, px)
        r_sphere_nm, gamma = float(analysis.r_sphere_nm), float(analysis.roughness)
        summary.update(main_id=result.main_id, r_sphere_nm=r_sphere_nm, roughness=gamma,
                       n_convex_runs=len(analysis.runs))
        files.append(("mask.npz", ctx.store_bytes(npz_bytes(mask=np.asarray(mask, bool), pixel_size_nm=np.float64(px)), ".npz"),
                      "application/octet-stream"))
    ctx.check()
    ids = [p.id for p in result.particles]
    ctx.progress(0.6, f"radius functions of {len(ids)} particles", force=True)
    rset = radial.radius_functions(result.labels, ids=ids, pixel_size_nm=px)
    r_nm = rset.sample(KAPPA_PUBLIC) * px if ids else np.zeros((0, KAPPA_PUBLIC))
    desc = descriptors2d.describe_nm(r_nm) if ids else {}
    ctx.check()
    ctx.progress(0.8, "overlay", force=True)
    overlay = seglib.overlay_png(tem.data, result)
    radial_path = ctx.scratch_dir / "radial.npz"
    rset.save(radial_path)
    files += [
        ("overlay.png", ctx.store_bytes(overlay, ".png"), "image/png"),
        ("radial.npz", ctx.store_file(radial_path, ".npz"), "application/octet-stream"),
        ("labels.npz", ctx.store_bytes(npz_bytes(labels=result.labels), ".npz"), "application/octet-stream"),
    ]
    rows = []
    for i, p in enumerate(result.particles):
        rows.append({
            "segmentation_id": seg_id, "particle_id": int(p.id), "accepted": bool(p.auto_accepted),
            "reason": p.auto_reason, "override": None,
            "centroid_row": float(p.centroid_px[0]), "centroid_col": float(p.centroid_px[1]),
            "area_nm2": float(p.area_nm2),
            "radius_function_nm": [round(float(x), 5) for x in r_nm[i]],
            "descriptors": to_jsonable({k: np.asarray(v)[i] for k, v in desc.items()}),
        })
    summary.update(n_particles=len(rows), n_accepted=sum(r["accepted"] for r in rows),
                   threshold=float(result.threshold), polarity=result.polarity,
                   segmenter_parameters=to_jsonable(result.parameters))
    prov = provenance(
        ctx,
        inputs=[{"image_id": image.id, "sha256": image.sha256, "pixel_size_nm": px,
                 "pixel_size_source": image.pixel_size_source}],
        parameters=params,
        outputs={name: stored.sha256 for name, stored, _ in files},
    )

    def write(conn):
        conn.execute(delete(particles).where(particles.c.segmentation_id == seg_id))
        if rows:
            conn.execute(particles.insert(), rows)
        conn.execute(update(segmentations).where(segmentations.c.id == seg_id).values(
            summary=summary, r_sphere_nm=r_sphere_nm, roughness=gamma, provenance=prov, completed_at=crud.now(),
        ))
        record_all(conn, "segmentation", seg_id, files)

    ctx.progress(0.95, "saving", force=True)
    return JobOutcome(result={"segmentation_id": seg_id, "n_particles": len(rows),
                              "n_accepted": summary["n_accepted"]}, write=write)
