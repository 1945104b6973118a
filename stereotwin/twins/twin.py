"""One digital twin: hull -> sphere packing -> closing -> descriptors (-> mesh).

:func:`build_twin` chains :func:`~stereotwin.twins.voxels.voxelize_hull`,
:func:`~stereotwin.twins.packing.pack_spheres` (``n = round(n_scale 3 V /
(4 pi r^3))``, §2.4), :func:`~stereotwin.twins.closing.close_packing` and
:func:`~stereotwin.twins.descriptors3d.describe_voxels`, timing each stage.
The hull's distance transform is dropped before the closing so that the peak
memory is that of the larger of the two stages, not their sum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from stereotwin.errors import ParameterError
from stereotwin.twins.closing import close_packing
from stereotwin.twins.descriptors3d import describe_voxels
from stereotwin.twins.packing import Packing, hull_distance_vox, pack_spheres
from stereotwin.twins.voxels import DEFAULT_VOXEL_SIZE_NM, as_radius_table, voxelize_hull


@dataclass
class Twin:
    """A closed sphere-packing particle on voxels.

    Attributes
    ----------
    voxels : ndarray of bool, shape (nz, ny, nx)
        The closed particle ``c_delta(B)``.
    origin_nm : ndarray (3,)
        Centre of voxel (0, 0, 0), nm, ``(z, y, x)``; the hull's star point is at 0.
    voxel_size_nm : float
    packing : Packing
    delta_nm : float
    descriptors : dict
        ``volume_nm3``, ``surface_area_nm2``, ``specific_surface_per_nm``, ``sphericity``.
    hull_volume_nm3 : float
        Voxel-counted volume of the hull realisation.
    timings_s : dict
        Wall time of each stage.
    hull_voxels, hull_origin_nm : optional
        The hull (kept when ``keep_hull=True``).
    """

    voxels: np.ndarray
    origin_nm: np.ndarray
    voxel_size_nm: float
    packing: Packing
    delta_nm: float
    descriptors: dict
    hull_volume_nm3: float
    timings_s: dict = field(default_factory=dict)
    hull_voxels: np.ndarray | None = None
    hull_origin_nm: np.ndarray | None = None

    def mesh(self, *, triangle_budget: int | None = 100_000, step: int | None = None):
        """Triangle mesh (trimesh, nm, xyz) of the closed particle; see :mod:`.mesh`."""
        from stereotwin.twins.mesh import voxels_to_mesh

        return voxels_to_mesh(self.voxels, voxel_size_nm=self.voxel_size_nm,
                              origin_nm=self.origin_nm, step=step,
                              triangle_budget=triangle_budget,
                              surface_area_nm2=self.descriptors["surface_area_nm2"])


def build_twin(
    radius,
    *,
    r_sphere_nm: float,
    delta_nm: float,
    voxel_size_nm: float = DEFAULT_VOXEL_SIZE_NM,
    n_scale: float = 1.0,
    n_spheres: int | None = None,
    seed=None,
    max_iterations: int = 10_000,
    stop_on_stall: bool = False,
    erosion: str = "paper",
    keep_hull: bool = False,
    parallel: int = 1,
    packing_options: dict | None = None,
) -> Twin:
    """Build one twin from a hull radius function.

    Parameters
    ----------
    radius : callable or RadiusTable
        Hull radius function ``directions (..., 3) xyz -> radii_nm``.
    r_sphere_nm, delta_nm : float
        Sphere radius and closing magnitude (nm).
    voxel_size_nm : float
        Default 0.102 nm (§3).
    n_scale : float
        Multiplies the sphere count of §2.4 (scenario analysis; 1 = paper).
    n_spheres : int, optional
        Explicit sphere count (overrides ``n_scale``).
    seed : int or SeedSequence
        Randomness of the packing.
    max_iterations, stop_on_stall
        Packing stopping rule (see :func:`pack_spheres`).
    erosion : {"paper", "adjunct"}
        Closing variant (see :mod:`.closing`).
    keep_hull : bool
        Keep the hull voxels in the result (for projections of the hull).
    parallel : int
        Threads for the distance transforms.
    packing_options : dict, optional
        Further keyword arguments of :func:`pack_spheres`.

    Returns
    -------
    Twin
    """
    if not (r_sphere_nm > 0) or not (delta_nm >= 0):
        raise ParameterError("r_sphere_nm must be > 0 and delta_nm >= 0")
    t = {}
    t0 = time.perf_counter()
    table = as_radius_table(radius)
    hull, hull_origin = voxelize_hull(table, voxel_size_nm=voxel_size_nm)
    t["voxelize"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    dist = hull_distance_vox(hull, parallel)
    t["hull_edt"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    packing = pack_spheres(
        hull, voxel_size_nm=voxel_size_nm, r_sphere_nm=r_sphere_nm, n_spheres=n_spheres,
        max_iterations=max_iterations, seed=seed, origin_nm=hull_origin, n_scale=n_scale,
        stop_on_stall=stop_on_stall, distance_vox=dist, parallel=parallel,
        **(packing_options or {}))
    t["pack"] = time.perf_counter() - t0
    del dist
    hull_volume = float(hull.sum()) * voxel_size_nm**3
    if not keep_hull:
        hull = None
        hull_origin = None
    t0 = time.perf_counter()
    closed, origin = close_packing(packing.centres_nm, r_sphere_nm, delta_nm,
                                   voxel_size_nm=voxel_size_nm, erosion=erosion,
                                   parallel=parallel)
    t["close"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    desc = describe_voxels(closed, voxel_size_nm)
    t["descriptors"] = time.perf_counter() - t0
    return Twin(voxels=closed, origin_nm=origin, voxel_size_nm=float(voxel_size_nm),
                packing=packing, delta_nm=float(delta_nm), descriptors=desc,
                hull_volume_nm3=hull_volume, timings_s=t, hull_voxels=hull,
                hull_origin_nm=hull_origin)
