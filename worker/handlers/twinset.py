"""``twinset`` jobs: draw digital twins from a fitted model (:func:`stereotwin.pipeline.draw_twin_set`).

A scenario (``n_scale``, ``r_sphere_nm``, ``delta_nm``) replaces the calibrated packing
parameters it names (:class:`stereotwin.twins.Scenario`); the rest stay as calibrated.
The twins are built in a :class:`worker.twinpool.TwinPool` of up to ``os.cpu_count()``
processes, fewer where the job's memory budget holds fewer twins at once (forked by the worker's fork server, they never import torch): a stop (cancel,
SIGTERM, time limit) kills them at once, they die with a killed worker, and every
finished twin is kept in the job folder so that a later attempt does not build it again.
The comparison histograms use the model's low-resolution particles (the same radius
functions the fit saw).
"""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy import delete, update

from app import crud
from app.schema import twins, twinsets
from stereotwin.jsonable import to_jsonable
from worker.handlers.common import (load_artefact_path, pipeline_callbacks, provenance, record_all,
                                    segmentation_input)
from worker.handlers.fit import load_measured
from worker.runner import JobContext, JobOutcome
from worker.twinpool import TwinPartials, TwinPool


def pool_size(count: int, twin_peak_bytes: int | None, memory_budget_bytes: int) -> int:
    """Processes for a twin set: one per core and twin, and no more than the job's memory
    budget holds at the estimated peak of one twin (``stereotwin.budget``, computed at POST)."""
    workers = max(1, min(count, os.cpu_count() or 1))
    if twin_peak_bytes:
        workers = min(workers, max(1, int(memory_budget_bytes // twin_peak_bytes)))
    return workers


def run(ctx: JobContext) -> JobOutcome:
    from stereotwin import pipeline

    ts_id = ctx.params["twinset_id"]
    with ctx.services.db.read() as conn:
        ts = crud.get_twinset(conn, ts_id)
        model = crud.get_model(conn, ts.model_id)
        model_path, model_art = load_artefact_path(ctx, conn, "model", model.id, "hull_model.pt")
        fit_job = crud.job_row(conn, model.job_id)
        lowres = {k: list(v) for k, v in fit_job.params["lowres_particles"].items()}
        measured = load_measured(ctx, conn, lowres)
        inputs = [{"model_id": model.id, "hull_model_sha256": model_art.sha256}]
        inputs += [segmentation_input(conn, s) | {"particle_ids": lowres[s], "role": "lowres"} for s in lowres]
    out_dir = ctx.scratch_dir / "twins"
    partials = TwinPartials(ctx.job_dir / "twins")
    if kept := partials.indices():
        ctx.progress(0.0, f"resuming: {len(kept)} of {ts.count} twins were built by an earlier attempt", force=True)
    workers = pool_size(int(ts.count), ctx.params.get("twin_peak_bytes"), ctx.services.settings.job_memory_budget_bytes)
    pool = TwinPool(workers, ctx.should_stop, partials)
    try:
        with pipeline_callbacks(ctx, 0.0, 0.95) as callbacks:
            result = pipeline.draw_twin_set(model_path, model.packing, count=int(ts.count), seed=int(ts.seed),
                                            voxel_size_nm=float(ts.voxel_size_nm), measured=measured,
                                            scenario=ts.scenario, out_dir=out_dir, model_name=model.id,
                                            executor=pool, max_workers=workers, **callbacks)
    finally:
        pool.shutdown()  # kills the processes instead when the job must stop
    ctx.progress(0.96, "storing meshes and figures", force=True)
    records = [to_jsonable(r) for r in result.records]
    files = []
    for rec in records:
        glb = rec.pop("glb", None)
        if not glb:
            raise RuntimeError(f"draw_twins wrote no GLB file for twin {rec['index']}")
        files.append((f"twin-{int(rec['index'])}.glb", ctx.store_file(out_dir / glb, ".glb"), "model/gltf-binary"))
    for name, path in result.figures.items():
        files.append((f"figure-{name}.png", ctx.store_file(Path(path), ".png"), "image/png"))
    histograms = to_jsonable(result.histograms)
    summary = {"count": len(records), "packing": to_jsonable(result.parameters), "scenario": result.scenario,
               "projection_pixel_size_nm": result.projection_pixel_size_nm, "figures": sorted(result.figures),
               "statistics": to_jsonable(result.summary)}
    prov = provenance(ctx, inputs=inputs,
                      parameters={"count": ts.count, "voxel_size_nm": ts.voxel_size_nm, "scenario": ts.scenario,
                                  "packing": to_jsonable(result.parameters)},
                      seeds={"twinset": int(ts.seed), "per_twin": [int(r["seed"]) for r in records]},
                      outputs={name: s.sha256 for name, s, _ in files})

    def write(conn):
        conn.execute(delete(twins).where(twins.c.twinset_id == ts_id))
        conn.execute(twins.insert(), [{"twinset_id": ts_id, "idx": int(r["index"]), "seed": int(r["seed"]), "record": r}
                                      for r in records])
        conn.execute(update(twinsets).where(twinsets.c.id == ts_id).values(
            histograms=histograms, summary=summary, provenance=prov, completed_at=crud.now(),
        ))
        record_all(conn, "twinset", ts_id, files)

    return JobOutcome(result={"twinset_id": ts_id, "count": len(records), "reused_twins": sorted(pool.restored)},
                      write=write)
