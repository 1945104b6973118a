from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobPublic

DESCRIPTOR_FIELDS = (
    "index", "seed", "volume_nm3", "surface_area_nm2", "specific_surface_per_nm", "sphericity",
    "area_nm2", "circumference_nm", "d_min_nm", "d_max_nm", "elongation",
)


class Scenario(BaseModel):
    """A what-if variation of the calibrated packing parameters (``None`` keeps the
    calibrated value); bounds as :class:`stereotwin.twins.scenario.Scenario`."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field("scenario", min_length=1, max_length=100)
    n_scale: float | None = Field(None, gt=0, le=10, description="Factor on the number of spheres.")
    r_sphere_nm: float | None = Field(None, gt=0, le=50)
    delta_nm: float | None = Field(None, ge=0, le=50)


class TwinSetCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    count: int = Field(100, ge=1, le=10_000)
    seed: int = Field(0, ge=0, le=2**63 - 1)
    voxel_size_nm: float = Field(0.102, gt=0, le=100)
    scenario: Scenario | None = None


class TwinSetPublic(BaseModel):
    id: str
    model_id: str
    status: str
    job: JobPublic
    count: int
    seed: int
    voxel_size_nm: float
    scenario: dict | None
    summary: dict | None
    figures: list[str] = Field(default_factory=list, description="Names for .../figures/{name}.png.")
    provenance: dict | None
    created_at: str
    completed_at: str | None
