"""Scenario analysis (paper §4, outlook): twins with user-chosen packing parameters.

"By systematically varying the parameters of the sphere packing model,
realistic but not (yet) synthesized particles with differing surface
morphologies can be simulated." A :class:`Scenario` overrides any of the three
parameters of the packing model (§2.2.2): the sphere count (as a factor
``n_scale`` on ``3 V / (4 pi r^3)``), the radius ``r_sphere_nm`` and the closing
magnitude ``delta_nm``; the hulls stay those of the fitted hull model. Pass it to
:func:`~stereotwin.twins.twinset.draw_twins` (``scenario=``); the twin set
records it.

Validation (:class:`~stereotwin.errors.ParameterError`, with a message a person
can act on): ``n_scale`` in ``(0, 10]``, ``r_sphere_nm`` in ``(0, 50]`` nm,
``delta_nm`` in ``[0, 50]`` nm, all finite; with a voxel size, ``r_sphere_nm``
must span at least two voxels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from stereotwin.config import SCENARIO_MAX_LENGTH_NM, SCENARIO_MAX_N_SCALE
from stereotwin.errors import ParameterError

MAX_N_SCALE = SCENARIO_MAX_N_SCALE
MAX_LENGTH_NM = SCENARIO_MAX_LENGTH_NM


def _opt_number(name, value, lo, hi, *, lo_open: bool):
    if value is None:
        return None
    if isinstance(value, bool):
        raise ParameterError(f"scenario {name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"scenario {name} must be a number, got {value!r}") from None
    bad_lo = v <= lo if lo_open else v < lo
    if not np.isfinite(v) or bad_lo or v > hi:
        bracket = "(" if lo_open else "["
        raise ParameterError(f"scenario {name} must lie in {bracket}{lo}, {hi}], got {value!r}")
    return v


@dataclass
class Scenario:
    """User-chosen packing parameters; ``None`` keeps the calibrated value.

    Attributes
    ----------
    name : str
    n_scale : float or None
        Factor on the §2.4 sphere count (1 = as calibrated).
    r_sphere_nm : float or None
        Sphere radius, nm.
    delta_nm : float or None
        Closing magnitude, nm.
    """

    name: str = "scenario"
    n_scale: float | None = None
    r_sphere_nm: float | None = None
    delta_nm: float | None = None

    def __post_init__(self):
        self.validate()

    def validate(self, voxel_size_nm: float | None = None) -> "Scenario":
        if not isinstance(self.name, str) or not self.name.strip():
            raise ParameterError("scenario name must be a non-empty string")
        self.n_scale = _opt_number("n_scale", self.n_scale, 0.0, MAX_N_SCALE, lo_open=True)
        self.r_sphere_nm = _opt_number("r_sphere_nm", self.r_sphere_nm, 0.0, MAX_LENGTH_NM,
                                       lo_open=True)
        self.delta_nm = _opt_number("delta_nm", self.delta_nm, 0.0, MAX_LENGTH_NM,
                                    lo_open=False)
        if voxel_size_nm is not None and self.r_sphere_nm is not None \
                and self.r_sphere_nm < 2 * voxel_size_nm:
            raise ParameterError(
                f"scenario r_sphere_nm = {self.r_sphere_nm} nm is below two voxels "
                f"({2 * voxel_size_nm} nm): spheres would not be resolved; use a larger "
                f"radius or a smaller voxel size")
        return self

    def apply(self, parameters):
        """A copy of ``parameters`` (:class:`PackingParameters`) with the overrides applied."""
        from stereotwin.twins.calibration import PackingParameters

        d = parameters.to_dict()
        for key in ("n_scale", "r_sphere_nm", "delta_nm"):
            value = getattr(self, key)
            if value is not None:
                d[key] = value
        return PackingParameters.from_dict(d)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Scenario":
        unknown = set(d) - {"name", "n_scale", "r_sphere_nm", "delta_nm"}
        if unknown:
            raise ParameterError(f"unknown scenario fields: {sorted(unknown)}")
        return cls(**d)
