"""``segmentation`` jobs: segment a stored image and describe its particles.

Loads the image, calls :func:`stereotwin.pipeline.measure_lowres` or
:func:`~stereotwin.pipeline.measure_highres` with the segmentation's parameters in a child
process that a cancel, a stopping worker or the time limit kills at once
(:func:`worker.child.run_in_child`: one call of the science, e.g. a Gaussian filter with
a huge sigma, cannot poll a flag), and stores
what it returns: ``radial.npz`` (every particle's radius function at the base resolution,
rejected ones too, so that a person can include one later; the fit reads it),
``labels.npz``, ``overlay.png``, for a high-resolution image ``mask.npz`` (the main
particle, for the packing calibration), one row per particle (kappa = 128 radius function
and 2D descriptors in nm) and the summary (with the segmenter's ``warnings``).
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, update

from app import crud
from app.schema import particles, segmentations
from worker.child import run_in_child
from worker.handlers.common import load_artefact_path, npz_bytes, provenance, record_all
from worker.runner import JobContext, JobOutcome

# The measurement takes this part of the job's progress (before: reading; after: saving).
MEASURE_SHARE = (0.15, 0.95)


def measure_image(path: str, pixel_size_nm: float, max_pixels: int, kind: str, parameters: dict, *, progress):
    """Read a stored image and measure it (runs in the job's killable child process)."""
    from stereotwin import intake, pipeline

    tem = intake.read_image(path, pixel_size_nm=pixel_size_nm, max_pixels=max_pixels)
    measure = pipeline.measure_lowres if kind == "lowres" else pipeline.measure_highres
    return measure(tem.data, float(pixel_size_nm), progress=progress, **parameters)


def run(ctx: JobContext) -> JobOutcome:
    seg_id = ctx.params["segmentation_id"]
    with ctx.services.db.read() as conn:
        seg = crud.get_segmentation(conn, seg_id)
        image = crud.get_image(conn, seg.image_id)
        path, _ = load_artefact_path(ctx, conn, "image", image.id, "original")
    ctx.progress(0.05, "reading the image", force=True)
    px = float(image.pixel_size_nm)
    params = dict(seg.parameters or {})
    lo, hi = MEASURE_SHARE
    result = run_in_child(ctx, measure_image, str(path), px, ctx.settings.max_image_pixels, seg.kind, params,
                          lo=lo, hi=hi, what="segmentation")

    files = []
    r_sphere_nm = gamma = None
    if seg.kind == "highres":
        r_sphere_nm, gamma = result.r_sphere_nm, result.roughness
        files.append(("mask.npz", ctx.store_bytes(npz_bytes(mask=result.mask, pixel_size_nm=np.float64(px)), ".npz"),
                      "application/octet-stream"))
    radial_path = ctx.scratch_dir / "radial.npz"
    result.radial.save(radial_path)
    files += [
        ("overlay.png", ctx.store_bytes(result.overlay_png, ".png"), "image/png"),
        ("radial.npz", ctx.store_file(radial_path, ".npz"), "application/octet-stream"),
        ("labels.npz", ctx.store_bytes(npz_bytes(labels=result.segmentation.labels), ".npz"),
         "application/octet-stream"),
    ]
    rows = [{
        "segmentation_id": seg_id, "particle_id": p["id"], "accepted": p["accepted"], "reason": p["reason"],
        "override": None, "centroid_row": p["centroid_px"][0], "centroid_col": p["centroid_px"][1],
        "area_nm2": p["area_nm2"], "radius_function_nm": [round(float(x), 5) for x in p["radius_function_nm"]],
        "descriptors": p["descriptors"], "edge_offset_px": p["edge_offset_px"],
        "edge_uncertainty_px": p["edge_uncertainty_px"],
    } for p in result.particles()]
    summary = result.summary()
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
