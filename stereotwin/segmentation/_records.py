"""The result types of the segmentation: :class:`ParticleRecord` and :class:`Segmentation`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..errors import ParameterError
from ..jsonable import to_jsonable


#: automatic rejection reasons, in the order in which they are tested
REASONS = ("border", "too_small", "agglomerate", "not_star_shaped")
#: reason of a particle a person excluded
EXCLUDED_BY_USER = "excluded_by_user"


@dataclass(frozen=True)
class ParticleRecord:
    """One connected component of the segmented particle phase.

    Attributes
    ----------
    id : int
        Label of the component in ``Segmentation.labels`` (1..N).
    accepted : bool
        Current decision (automatic, or a person's override).
    reason : str or None
        Why it is rejected: one of :data:`REASONS` or ``'excluded_by_user'``; ``None`` when
        accepted (automatically or included by a person).
    auto_accepted, auto_reason : bool, str or None
        The automatic decision, kept so that overrides are reversible.
    overridden : bool
        True when ``accepted`` comes from a person's override that differs from the
        automatic decision.
    flags : tuple of str
        Every automatic criterion that fired (the reason is the first of them).
    centroid_px : (float, float)
        Centre of mass ``(row, col)`` of the component's pixels, in pixels.
    area_px : int
        Number of pixels.
    area_nm2 : float
        ``area_px * pixel_size_nm**2``.
    equivalent_radius_nm : float
        Radius of the disc of the same area, ``sqrt(area_nm2 / pi)``.
    bbox : (int, int, int, int)
        ``(r0, c0, r1, c1)``, half-open, in pixels.
    touches_border : bool
        The bounding box reaches the image edge.
    solidity : float
        ``area_px`` over the number of lattice points of the convex hull of the pixel centres
        (Pick: ``A + B/2 + 1``), at most 1; ~1 for a digitised convex set.
    n_cores : int
        Number of maxima of the distance transform of depth >= ``core_depth_px`` (h-maxima).
    core_depth_px : float
        The depth ``h`` used for this component, in pixels.
    max_distance_px : float
        Largest distance from a pixel of the component to the background (inscribed radius).
    star_defect_px : float
        Largest, over rays from the centroid, of (last inside sample - first outside sample):
        how far a ray leaving the mask re-enters it. 0 for a star-shaped mask; ``inf`` when the
        centroid lies outside the mask.
    neighbour_gap_px : float or None
        ``None`` when no other component lies within ``neighbour_gap_px`` of this one,
        otherwise that parameter's value (the component has a close neighbour).
    touching_components : int
        Number of other components joined to this one by pixels that differ from the local
        background by more than ``local_k_sigma`` times its noise (particles that touch in
        the specimen but that the threshold split apart); > 0 makes it an agglomerate.
    thickness_misfit : float
        Relative RMS residual of a quadratic fit to the squared projected thickness over the
        component's interior (``nan`` when not computed): ~0.05 for one convex particle,
        0.25-0.4 for two stacked (overlapping) ones; see :func:`_thickness_misfit`.
    mean_intensity : float
        Mean grey value of the (unsmoothed) image over the component (summed in float64).
    neck_ratio : float
        For two or more cores: min over the cores but the highest of (distance-transform level
        of the saddle through which the core joins a higher one) / (the core's own peak
        distance), see :func:`_neck_ratio`; 1.0 for one core. Low (< 0.5) at the neck of two
        touching particles, 0.8-0.95 along one elongated particle.
    edge_offset_px : float
        ``edge='thickness'``: how far (px, outwards) the particle's edge was moved from the
        threshold edge to where its fitted squared thickness reaches zero; 0 for the
        threshold edges. Area, centroid, bbox, border contact and mean intensity are those
        of the grown mask; the other measures, and the decision, of the threshold component.
    edge_uncertainty_px : float
        Standard error (px) of that offset from the fit's residuals, scaled by the square
        root of the image noise's correlation area (``nan`` for the threshold edges); for a particle without a usable fit, which gets the median offset,
        the spread (1.4826 MAD) of the fitted offsets.
    """

    id: int
    accepted: bool
    reason: str | None
    auto_accepted: bool
    auto_reason: str | None
    overridden: bool
    flags: tuple[str, ...]
    centroid_px: tuple[float, float]
    area_px: int
    area_nm2: float
    equivalent_radius_nm: float
    bbox: tuple[int, int, int, int]
    touches_border: bool
    solidity: float
    n_cores: int
    core_depth_px: float
    max_distance_px: float
    star_defect_px: float
    neighbour_gap_px: float | None
    touching_components: int
    thickness_misfit: float
    mean_intensity: float
    neck_ratio: float = 1.0
    edge_offset_px: float = 0.0
    edge_uncertainty_px: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain Python numbers, lists for tuples, ``None`` for inf)."""
        out = {}
        for f in dataclasses.fields(self):
            out[f.name] = to_jsonable(getattr(self, f.name))
        return out


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment_lowres` / :func:`segment_highres`.

    Attributes
    ----------
    labels : ndarray, shape (H, W), int32
        Component labels, 0 = background; ``particles[k].id`` indexes it.
    particles : list of ParticleRecord
        One record per component, in label order.
    pixel_size_nm : float
        Pixel size in nm.
    threshold : float
        Grey-level threshold that defines the edge (Otsu's, or the local one), on the
        flattened, smoothed image; for ``edge='thickness'`` Otsu's, the edge the particles
        were grown from (by ``ParticleRecord.edge_offset_px``).
    polarity : {'dark', 'bright'}
        ``'dark'``: particles darker than the background (bright field).
    parameters : dict
        Every parameter used and the derived levels (Otsu threshold, background level and
        noise, ...), JSON-ready.
    main_id : int or None
        For :func:`segment_highres`: the id of the main particle.
    """

    labels: np.ndarray
    particles: list[ParticleRecord]
    pixel_size_nm: float
    threshold: float
    polarity: str
    parameters: dict = field(default_factory=dict)
    main_id: int | None = None

    @property
    def accepted_ids(self) -> list[int]:
        """Ids of the accepted particles, ascending."""
        return [p.id for p in self.particles if p.accepted]

    @property
    def rejected_ids(self) -> list[int]:
        """Ids of the rejected particles, ascending."""
        return [p.id for p in self.particles if not p.accepted]

    def record(self, particle_id: int) -> ParticleRecord:
        """The record of one particle; raises ParameterError for an unknown id."""
        index = self._index()
        if particle_id not in index:
            raise ParameterError(f"no particle with id {particle_id!r} in this segmentation")
        return self.particles[index[particle_id]]

    def _index(self) -> dict[int, int]:
        return {p.id: k for k, p in enumerate(self.particles)}

    def with_overrides(self, overrides: Mapping[int, bool]) -> "Segmentation":
        """A copy in which a person's decisions replace the automatic ones.

        Parameters
        ----------
        overrides : mapping int -> bool
            Particle id -> accept (True) or exclude (False). Applied on top of the current
            decisions. Including a particle sets ``reason=None``; excluding one sets
            ``reason='excluded_by_user'``. Overriding a particle to its automatic decision
            restores the automatic record (reason included), so every override is reversible.

        Raises
        ------
        ParameterError
            For an id that is not a particle of this segmentation or a value that is not a bool.
        """
        if not isinstance(overrides, Mapping):
            raise ParameterError("overrides must be a mapping of particle id -> bool")
        index = self._index()
        particles = list(self.particles)
        for pid, accept in overrides.items():
            if isinstance(pid, (bool, np.bool_)) or not isinstance(pid, (int, np.integer)):
                raise ParameterError(f"particle id must be an int, got {pid!r}")
            if int(pid) not in index:
                raise ParameterError(
                    f"no particle with id {int(pid)} in this segmentation "
                    f"(ids are 1..{len(self.particles)})"
                )
            if not isinstance(accept, (bool, np.bool_)):
                raise ParameterError(f"override of particle {int(pid)} must be True or False")
            k = index[int(pid)]
            rec = particles[k]
            accept = bool(accept)
            if accept == rec.auto_accepted:
                new = dataclasses.replace(
                    rec, accepted=rec.auto_accepted, reason=rec.auto_reason, overridden=False
                )
            else:
                new = dataclasses.replace(
                    rec,
                    accepted=accept,
                    reason=None if accept else EXCLUDED_BY_USER,
                    overridden=True,
                )
            particles[k] = new
        return dataclasses.replace(self, particles=particles)

    def without_overrides(self) -> "Segmentation":
        """A copy with every automatic decision restored."""
        return self.with_overrides({p.id: p.auto_accepted for p in self.particles})

    def accepted_mask(self) -> np.ndarray:
        """Boolean (H, W) mask of the accepted particles."""
        lut = np.zeros(len(self.particles) + 1, dtype=bool)
        for p in self.particles:
            lut[p.id] = p.accepted
        return lut[self.labels]

    def to_records(self) -> list[dict[str, Any]]:
        """JSON-ready list of the particle records (one dict each)."""
        return [p.to_dict() for p in self.particles]
