"""``fit`` jobs: fit the hull model (GAN) and calibrate the sphere packing.

Inputs are the accepted particles of the low-resolution segmentations (the user's
overrides applied, as snapshotted into the job when the model was created) and the
main-particle masks of the high-resolution segmentations. The radius functions of
several images are combined in the pixel unit of the first low-resolution image
(READING item 1: one reference unit; :meth:`stereotwin.radial.RadialSet.concat`).

The fit checkpoints to ``<data_dir>/checkpoints/<job_id>/checkpoint.pt``; a retry of the
job (after a crash, an expired lease or a graceful release) resumes from it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from sqlalchemy import update

from app import crud
from app.schema import models
from stereotwin.jsonable import to_jsonable
from worker.handlers.common import load_artefact_path, provenance, record_all, segmentation_input
from worker.runner import JobContext, JobInterrupted, JobOutcome

FIT_SHARE = 0.8  # progress fraction given to the GAN fit; the rest is the packing calibration
MAX_CURVE_POINTS = 500


def thin_curves(curves: dict, max_points: int = MAX_CURVE_POINTS) -> dict:
    """Every curve cut to at most ``max_points`` evenly spaced points (with its step index)."""
    out = {}
    for name, values in curves.items():
        values = list(values)
        if not values:
            continue
        idx = np.unique(np.linspace(0, len(values) - 1, min(max_points, len(values))).round().astype(int))
        out[name] = {"index": idx.tolist(), "values": to_jsonable([values[i] for i in idx])}
    return out


def fit_config_kwargs(params: dict) -> dict:
    keys = ("steps", "batch_size", "lr_generator", "lr_discriminator", "kappa", "use_discriminator", "seed",
            "checkpoint_every")
    return {k: params[k] for k in keys if params.get(k) is not None}


def load_measured(ctx: JobContext, conn, lowres: dict[str, list[int]]):
    """The accepted particles' radius functions, combined in one pixel unit."""
    from stereotwin.radial import RadialSet

    sets = []
    for seg_id, ids in lowres.items():
        path, _ = load_artefact_path(ctx, conn, "segmentation", seg_id, "radial.npz")
        sets.append(RadialSet.load(path).select(ids))
    reference = sets[0].pixel_size_nm
    return RadialSet.concat(sets, reference_pixel_size_nm=reference) if len(sets) > 1 else sets[0]


def load_masks(ctx: JobContext, conn, highres: dict[str, list[int]]):
    masks = []
    for seg_id in highres:
        path, _ = load_artefact_path(ctx, conn, "segmentation", seg_id, "mask.npz")
        with np.load(path, allow_pickle=False) as z:
            masks.append((z["mask"].astype(bool), float(z["pixel_size_nm"])))
    return masks


def as_dict(obj) -> dict:
    if hasattr(obj, "to_dict"):
        return to_jsonable(obj.to_dict())
    if dataclasses.is_dataclass(obj):
        return to_jsonable(dataclasses.asdict(obj))
    return to_jsonable(dict(vars(obj)))


def fraction_of(report) -> tuple[float | None, str | None]:
    """Best-effort (fraction, message) of a science progress report."""
    if isinstance(report, (int, float)):
        return float(report), None
    if isinstance(report, dict):
        total = report.get("total") or report.get("total_steps")
        step = report.get("step", report.get("done"))
        frac = report.get("fraction")
        if frac is None and total and step is not None:
            frac = float(step) / float(total)
        msg = report.get("message") or (f"{report['stage']} {step}/{total}" if "stage" in report and total else report.get("stage"))
        return (None if frac is None else float(frac)), msg
    for a, b in (("step", "total_steps"), ("done", "total"), ("iteration", "total")):
        if hasattr(report, a) and hasattr(report, b) and getattr(report, b):
            return getattr(report, a) / getattr(report, b), getattr(report, "message", None)
    frac = getattr(report, "fraction", None)
    return (None if frac is None else float(frac)), getattr(report, "message", None)


# Shares of the calibration's stages in its progress (measured: the bisection takes ~3/4).
CALIBRATION_STAGES = {"packing": (0.0, 0.25), "bisection": (0.25, 1.0)}


class StagedProgress:
    """Maps a science progress report (``stage``, ``step``, ``total``) into ``[lo, hi]`` of
    the job's progress, stage by stage, never going backwards; checks for a stop request."""

    def __init__(self, ctx: JobContext, lo: float, hi: float, stages: dict, default_message: str) -> None:
        self.ctx, self.lo, self.hi, self.stages, self.default = ctx, lo, hi, stages, default_message
        self.last = lo

    def __call__(self, report=None, *args, **kwargs) -> None:
        frac, msg = fraction_of(report)
        if frac is not None:
            stage = report.get("stage") if isinstance(report, dict) else getattr(report, "stage", None)
            a, b = self.stages.get(stage, (0.0, 1.0))
            value = self.lo + (self.hi - self.lo) * (a + (b - a) * min(1.0, max(0.0, frac)))
            self.last = max(self.last, value)
            self.ctx.progress(self.last, msg or self.default)
        self.ctx.check()


def run(ctx: JobContext) -> JobOutcome:
    from stereotwin.hull import FitCancelled, FitConfig, fit_hull_model
    from stereotwin.twins import calibrate_packing

    model_id = ctx.params["model_id"]
    lowres = {k: list(v) for k, v in ctx.params["lowres_particles"].items()}
    highres = {k: list(v) for k, v in ctx.params["highres_particles"].items()}
    with ctx.services.db.read() as conn:
        row = crud.get_model(conn, model_id)
        params = dict(row.parameters)
        measured = load_measured(ctx, conn, lowres)
        masks = load_masks(ctx, conn, highres)
        inputs = [segmentation_input(conn, s) | {"particle_ids": lowres[s], "role": "lowres"} for s in lowres]
        inputs += [segmentation_input(conn, s) | {"role": "highres"} for s in highres]
    config = FitConfig(**fit_config_kwargs(params))
    if ctx.checkpoint_path.exists():
        previous = ctx.services.queue.get(ctx.job_id).progress
        ctx.progress(previous, "resuming the fit from its checkpoint", force=True)
    else:
        ctx.progress(0.0, f"fitting the hull model on {len(measured)} particles", force=True)

    def on_fit(p) -> None:
        loss = p.losses.get("total") if p.losses else None
        msg = f"fit step {p.step}/{p.total_steps}" + (f", loss {loss:.4g}" if loss is not None else "")
        ctx.progress(FIT_SHARE * p.step / max(1, p.total_steps), msg)

    try:
        hull = fit_hull_model(measured, config, progress=on_fit, checkpoint_path=ctx.checkpoint_path,
                              should_stop=ctx.should_stop)
    except FitCancelled:
        raise JobInterrupted() from None
    ctx.check()
    ctx.progress(FIT_SHARE, "calibrating the sphere packing", force=True)

    calibration = StagedProgress(ctx, FIT_SHARE, 1.0, CALIBRATION_STAGES, "calibrating the sphere packing")

    packing = calibrate_packing(hull, masks, n_hulls=int(params["n_calibration_hulls"]), seed=int(params["seed"]),
                                voxel_size_nm=float(params["voxel_size_nm"]), progress=calibration)
    model_path = ctx.scratch_dir / "hull_model.pt"
    hull.save(model_path)
    packing_dict = as_dict(packing)
    stored = ctx.store_file(model_path, ".pt")
    files = [("hull_model.pt", stored, "application/octet-stream")]
    curves = thin_curves(hull.curves)
    prov = provenance(
        ctx, inputs=inputs, parameters=params, seeds={"fit": config.seed, "calibration": int(params["seed"])},
        fit=to_jsonable(hull.provenance), fit_config=to_jsonable(config.to_dict()),
        outputs={"hull_model.pt": stored.sha256},
    )
    r_sphere_nm = float(packing.r_sphere_nm)
    delta_nm = float(packing.delta_nm)

    def write(conn):
        conn.execute(update(models).where(models.c.id == model_id).values(
            r_sphere_nm=r_sphere_nm, delta_nm=delta_nm, curves=curves, packing=packing_dict, provenance=prov,
            completed_at=crud.now(),
        ))
        record_all(conn, "model", model_id, files)

    return JobOutcome(result={"model_id": model_id, "r_sphere_nm": r_sphere_nm, "delta_nm": delta_nm,
                              "resumed_from_step": hull.provenance.get("resumed_from_step")}, write=write)
