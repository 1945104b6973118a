"""Memory and work of the voxel jobs, estimated from the particle size before they run.

The service refuses a twin set or a fit whose estimate exceeds its memory or work budget
(issue 10, docs/service.md "Work budget"): a voxel size of 0.001 nm asks one process for
~190 TiB for a 30 nm particle, a scenario ``delta_nm`` of 50 nm pads every twin's grid by
490 voxels per side, ``count`` or ``steps x batch_size`` can ask for weeks. The estimate
needs only numbers the service holds when the request arrives: the particle size, the
voxel size and the packing parameters.

**Size.** ``extent_nm`` is the largest diameter of the particles. Every grid of a twin
is cropped to a bounding box of the hull (grown by the packing margin and the closing's
padding), and the bounding box of a body of diameter ``D`` fits in a cube of side ``D``;
the estimate takes that cube (exact for a ball, up to ~2x too large for an elongated
body). The service gives the largest measured maximum diameter (``d_max_nm``) of the
fit's accepted low-resolution particles (the model record holds no hull size).

**Memory** of one process: the grids a twin allocates, stage by stage, at their dtypes
(bool 1 byte, EDTs float32 4 bytes), the peak being the largest stage:

* packing: the hull and the packing domain (bool) and the domain's EDT (float32),
  :data:`PACKING_BYTES_PER_VOXEL`, or the voxelisation's chunked lookups;
* closing: the rasterised balls and the closing's masks on the grid padded by
  ``ceil(delta / v) + 1`` voxels, with the hull kept for its projection,
  :data:`CLOSING_BYTES_PER_VOXEL`;
* export: the closed and filled twin, the marching-cubes input (at the block size the
  triangle budget allows) and the raw triangles, :data:`BYTES_PER_TRIANGLE`.

The calibration closes one (hull, delta) at a time; its peak is the closing at the top
of the delta bracket (20 nm of padding on every side).

**Work** is in core-seconds, from rates measured on the twin pipeline
(``bench/bench_budget.py``, docs/service.md): voxel passes of a twin, of a calibration
bisection step, sphere moves of the packing (:data:`STALL_ITERATIONS` under the stall
rule, else the iteration cap) and generator samples of the hull fit (``steps x batch_size``).

Pure Python (no numpy): the API imports this module, which must not import
:mod:`stereotwin.twins`; the constants that mirror the twins' own (margins, the delta
bracket, the triangle budget) are checked against them by
``stereotwin/tests/test_budget.py``, and the bytes against measured allocations (a change
of the twin pipeline's memory shows there first).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from stereotwin.config import CALIBRATION_DEFAULTS, FIT_DEFAULTS

__all__ = [
    "Estimate", "calibration_estimate", "fit_estimate", "twin_estimate", "twin_set_estimate",
]

# -- the twin pipeline's own constants (checked equal to them by the tests) --------------
#: Empty voxels :func:`~stereotwin.twins.voxels.voxelize_hull` keeps around the hull.
HULL_MARGIN_VOX = 2
#: :data:`stereotwin.twins.packing.SILHOUETTE_MARGIN_PER_RADIUS`: domain growth in radii.
SILHOUETTE_MARGIN_PER_RADIUS = 0.25
#: Upper end of the calibration's delta bracket (``calibration.DELTA_RANGE_NM``), nm.
CALIBRATION_DELTA_MAX_NM = 20.0
#: :data:`stereotwin.twins.mesh.DEFAULT_TRIANGLE_BUDGET` and the marching cubes' triangles
#: per voxel face (``mesh._TRIANGLES_PER_FACE_AREA``).
TRIANGLE_BUDGET = 100_000
TRIANGLES_PER_FACE = 3.0

# -- memory of each stage (dtypes; measured with tracemalloc: bench/bench_budget.py) -----
#: Hull (1) + domain (1) + the domain's EDT (float32, 4) and the packing's own arrays
#: while packing (6.6-6.9 measured on 20-30 nm balls).
PACKING_BYTES_PER_VOXEL = 7.0
#: The voxelisation's chunked per-voxel lookups (coordinates, angles and radii of at most
#: 2 M voxels at a time: ~50 MB measured; ~13 bytes per voxel of a small grid), on top of
#: the grids while a hull is voxelised.
VOXELIZE_CHUNK_BYTES = 64 << 20
VOXELIZE_BYTES_PER_VOXEL = 13.0
#: Closing, per voxel of the padded grid: the rasterised balls and the capped distance
#: thresholds' bool masks (1.5-1.7 measured).
CLOSING_BYTES_PER_VOXEL = 2.0
#: The calibration closes one (hull, delta) at a time (``twins.virtual_views``); the
#: closed crop (bool) is kept while it is projected.
CALIBRATION_CROP_BYTES_PER_VOXEL = 1.0
#: Export, per voxel of the closed twin: the closed and the filled twin (bool), then the
#: marching-cubes input: at block size 1 the padded grid as float32 (1 + 4), else the block
#: sums (uint8, uint16 from 7^3 on, one strided copy) and their float32 means per block.
TWIN_COPIES_BYTES_PER_VOXEL = 2.0
MESH_FIELD_BYTES_PER_VOXEL = 5.0
MESH_FIELD_BYTES_PER_BLOCK = 4.0
#: Vertices, faces and the simplifier's copies per raw triangle, and what does not grow
#: with the mesh (~130 B and ~20 MB measured on 60 k - 360 k triangles).
BYTES_PER_TRIANGLE = 130.0
MESH_FIXED_BYTES = 20 << 20
#: A raw mesh has fewer than (s + 1)^2 / s^2 <= 4 times the budget's triangles.
MAX_TRIANGLES_PER_BUDGET = 4.0

# -- work rates (core-seconds; bench/bench_budget.py, docs/service.md) -------------------
#: A twin's voxel passes (voxelise, EDT, close, fill, describe, mesh) per closing-grid voxel.
TWIN_SECONDS_PER_VOXEL = 2.5e-7
#: One bisection step of the calibration (erosion EDT, crop, three projections) per voxel.
BISECTION_SECONDS_PER_VOXEL = 1e-7
#: One packing iteration per sphere (tree query, move, guard).
SECONDS_PER_SPHERE_ITERATION = 1.0e-6
#: Iterations of a packing under the stall rule (it stops after 2-3 windows of 100 on the
#: twins of docs/twins.md: 300 on the 30 nm twin); the cap when the rule is off.
STALL_ITERATIONS = 300
#: One generator sample of the hull fit per step (critic steps included; the default fit,
#: 6000 steps x 512, takes ~2.5 min on one core: docs/hull.md).
FIT_SECONDS_PER_SAMPLE = 5.0e-5


@dataclass(frozen=True)
class Estimate:
    """What a job will need, estimated before it runs.

    Attributes
    ----------
    peak_bytes : int
        Largest allocation of one process of the job (one twin, the calibration).
    work_s : float
        Core-seconds of the whole job.
    grid_voxels : int
        Voxels of its largest grid.
    detail : dict
        The terms, by name (bytes, seconds, voxels, spheres), for the error message.
    """

    peak_bytes: int
    work_s: float
    grid_voxels: int
    detail: dict = field(default_factory=dict)


def _check(name: str, value: float, *, allow_zero: bool = False) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return value


def _voxels_across(length_nm: float, voxel_size_nm: float) -> float:
    ratio = length_nm / voxel_size_nm
    if not math.isfinite(ratio):  # a subnormal voxel size: no grid could be allocated
        raise ValueError(f"{length_nm!r} nm in voxels of {voxel_size_nm!r} nm is not a finite count")
    return ratio


def _cube(side_nm: float, voxel_size_nm: float, pad_vox: int) -> int:
    """Voxels of a cubic grid of ``side_nm`` plus ``pad_vox`` voxels on every side."""
    n = math.ceil(_voxels_across(side_nm, voxel_size_nm)) + 1 + 2 * pad_vox
    return n**3


def _closing_pad_vox(delta_nm: float, voxel_size_nm: float) -> int:
    """Voxels around the packing's bounding box on the closing grid: the packing grid's
    margin (1) and the closing's padding ``ceil(delta / v) + 1``. The balls stay within
    the packing domain (measured: within a voxel of it)."""
    return 1 + math.ceil(_voxels_across(delta_nm, voxel_size_nm)) + 1


def _voxelize_bytes(voxels: int) -> float:
    """A grid of ``voxels`` being voxelised: its bool output and the chunked lookups."""
    return voxels + min(VOXELIZE_CHUNK_BYTES, VOXELIZE_BYTES_PER_VOXEL * voxels)


def _margin_nm(r_sphere_nm: float) -> float:
    return SILHOUETTE_MARGIN_PER_RADIUS * r_sphere_nm


def _sphere_count(diameter_nm: float, r_sphere_nm: float, n_scale: float) -> int:
    """``n_scale 3 V / (4 pi r^3)`` of a ball of ``diameter_nm`` (§2.4; the largest volume
    a body of that diameter has)."""
    return max(1, round(n_scale * (diameter_nm / (2.0 * r_sphere_nm)) ** 3))


def _iterations(max_iterations: int, stop_on_stall: bool) -> int:
    return min(int(max_iterations), STALL_ITERATIONS) if stop_on_stall else int(max_iterations)


def _mesh_bytes(diameter_nm: float, voxel_size_nm: float, twin_voxels: int) -> float:
    """The export's marching-cubes input and raw triangles (block size as
    :func:`~stereotwin.twins.mesh.auto_step` chooses it from the surface of a ball)."""
    faces = TRIANGLES_PER_FACE * math.pi * diameter_nm**2 / voxel_size_nm**2
    s = max(1, math.floor(math.sqrt(max(faces, 1.0) / TRIANGLE_BUDGET)))
    triangles = min(faces / s**2, MAX_TRIANGLES_PER_BUDGET * TRIANGLE_BUDGET)
    if s == 1:
        field_bytes = MESH_FIELD_BYTES_PER_VOXEL * twin_voxels
    else:
        sums = (2.0 if s**3 > 255 else 1.0) * (1.0 + 1.0 / s)
        field_bytes = sums * twin_voxels + MESH_FIELD_BYTES_PER_BLOCK * twin_voxels / s**3
    return field_bytes + BYTES_PER_TRIANGLE * triangles + MESH_FIXED_BYTES


def twin_estimate(extent_nm: float, voxel_size_nm: float, *, r_sphere_nm: float,
                  delta_nm: float, n_scale: float = 1.0, max_iterations: int = 10_000,
                  stop_on_stall: bool = True) -> Estimate:
    """Memory and work of one twin (:func:`stereotwin.twins.build_twin` and its export).

    Parameters
    ----------
    extent_nm : float
        Largest diameter of the hull, nm.
    voxel_size_nm : float
        Voxel side length, nm.
    r_sphere_nm, delta_nm : float
        Sphere radius and closing magnitude, nm.
    n_scale : float
        Factor on the sphere count.
    max_iterations, stop_on_stall
        Packing stopping rule (a model's ``packing``; the calibration's default is the
        stall rule).

    Returns
    -------
    Estimate
        ``detail``: ``hull_voxels``, ``closing_voxels``, ``n_spheres`` and the bytes of the
        ``packing``, ``closing`` and ``export`` stages.
    """
    d = _check("extent_nm", extent_nm)
    v = _check("voxel_size_nm", voxel_size_nm)
    r = _check("r_sphere_nm", r_sphere_nm)
    delta = _check("delta_nm", delta_nm, allow_zero=True)
    domain_nm = d + 2.0 * _margin_nm(r)
    hull_vox = _cube(d, v, HULL_MARGIN_VOX)
    domain_vox = _cube(domain_nm, v, HULL_MARGIN_VOX)
    closing_vox = _cube(domain_nm, v, _closing_pad_vox(delta, v))
    twin_vox = _cube(domain_nm, v, 1)
    n = _sphere_count(domain_nm, r, _check("n_scale", n_scale))
    stages = {
        "packing_bytes": max(PACKING_BYTES_PER_VOXEL * domain_vox, hull_vox + _voxelize_bytes(domain_vox)),
        "closing_bytes": CLOSING_BYTES_PER_VOXEL * closing_vox + hull_vox,
        "export_bytes": TWIN_COPIES_BYTES_PER_VOXEL * twin_vox + hull_vox + _mesh_bytes(d, v, twin_vox),
    }
    work = (TWIN_SECONDS_PER_VOXEL * closing_vox
            + SECONDS_PER_SPHERE_ITERATION * n * _iterations(max_iterations, stop_on_stall))
    return Estimate(peak_bytes=int(max(stages.values())), work_s=float(work),
                    grid_voxels=int(closing_vox),
                    detail={"hull_voxels": hull_vox, "closing_voxels": closing_vox, "n_spheres": n,
                            **{k: int(b) for k, b in stages.items()}})


def twin_set_estimate(count: int, extent_nm: float, voxel_size_nm: float, **packing) -> Estimate:
    """A twin set: the memory of one twin (one pool process), the work of ``count`` twins.

    ``packing``: the keyword arguments of :func:`twin_estimate` (``r_sphere_nm``,
    ``delta_nm``, ``n_scale``, ``max_iterations``, ``stop_on_stall``). A pool of ``p``
    processes holds ``p`` twins at once: the memory budget is per process (docs/service.md).
    """
    one = twin_estimate(extent_nm, voxel_size_nm, **packing)
    return Estimate(peak_bytes=one.peak_bytes, work_s=int(count) * one.work_s,
                    grid_voxels=one.grid_voxels, detail=dict(one.detail, count=int(count)))


def calibration_estimate(extent_nm: float, voxel_size_nm: float, *, r_sphere_nm: float,
                         n_hulls: int = CALIBRATION_DEFAULTS["n_hulls"],
                         max_iterations: int = 10_000, stop_on_stall: bool = True) -> Estimate:
    """Memory and work of :func:`stereotwin.twins.calibrate_packing`.

    Each hull is packed once (as a twin's packing), then every bisection step closes at
    most ``n_hulls`` of them, one at a time, on a grid padded for that step's delta: the
    peak is the closing at the top of the bracket (:data:`CALIBRATION_DELTA_MAX_NM`), where
    a bisection ends when the measured outline is smoother than every closing. The
    bisection runs ``ceil(log2(delta_max / (v / 2)))`` steps (tolerance half a voxel).

    Parameters
    ----------
    extent_nm, voxel_size_nm : float
        Largest hull diameter and voxel size, nm.
    r_sphere_nm : float
        Sphere radius, nm (the high-resolution outlines' estimate).
    n_hulls : int
        Most hulls closed per bisection step.
    max_iterations, stop_on_stall
        Packing stopping rule (the calibration's defaults).

    Returns
    -------
    Estimate
    """
    d = _check("extent_nm", extent_nm)
    v = _check("voxel_size_nm", voxel_size_nm)
    r = _check("r_sphere_nm", r_sphere_nm)
    hulls = int(n_hulls)
    if hulls < 1:
        raise ValueError(f"n_hulls must be >= 1, got {n_hulls!r}")
    domain_nm = d + 2.0 * _margin_nm(r)
    domain_vox = _cube(domain_nm, v, HULL_MARGIN_VOX)
    closing_vox = _cube(domain_nm, v, _closing_pad_vox(CALIBRATION_DELTA_MAX_NM, v))
    steps = max(1, math.ceil(math.log2(CALIBRATION_DELTA_MAX_NM / (0.5 * v))))
    n = _sphere_count(domain_nm, r, 1.0)
    peak = max(PACKING_BYTES_PER_VOXEL * domain_vox, domain_vox + _voxelize_bytes(domain_vox),
               CLOSING_BYTES_PER_VOXEL * closing_vox + CALIBRATION_CROP_BYTES_PER_VOXEL * _cube(domain_nm, v, 1))
    work = hulls * (TWIN_SECONDS_PER_VOXEL * domain_vox
                    + SECONDS_PER_SPHERE_ITERATION * n * _iterations(max_iterations, stop_on_stall)
                    + BISECTION_SECONDS_PER_VOXEL * (steps + 1) * closing_vox)
    return Estimate(peak_bytes=int(peak), work_s=float(work), grid_voxels=int(closing_vox),
                    detail={"closing_voxels": closing_vox, "n_hulls": hulls, "bisection_steps": steps,
                            "n_spheres": n})


def fit_estimate(extent_nm: float, voxel_size_nm: float, *, r_sphere_nm: float,
                 steps: int = FIT_DEFAULTS["steps"], batch_size: int = FIT_DEFAULTS["batch_size"],
                 n_hulls: int = CALIBRATION_DEFAULTS["n_hulls"]) -> Estimate:
    """A fit job: the hull GAN (``steps x batch_size`` generator samples) and the
    calibration (:func:`calibration_estimate`); the peak is the calibration's (the GAN's
    tensors are a few MB).

    Returns
    -------
    Estimate
        ``detail``: the calibration's, with ``fit_work_s`` and ``calibration_work_s``.
    """
    cal = calibration_estimate(extent_nm, voxel_size_nm, r_sphere_nm=r_sphere_nm, n_hulls=n_hulls)
    gan = FIT_SECONDS_PER_SAMPLE * int(steps) * int(batch_size)
    return Estimate(peak_bytes=cal.peak_bytes, work_s=gan + cal.work_s, grid_voxels=cal.grid_voxels,
                    detail=dict(cal.detail, fit_work_s=gan, calibration_work_s=cal.work_s))
