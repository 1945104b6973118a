from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobPublic


class ModelParameters(BaseModel):
    """Fit settings; defaults are the paper's (section 2.3.4) where it gives them."""

    model_config = ConfigDict(extra="forbid")

    steps: int = Field(2000, ge=1, le=1_000_000, description="Generator steps.")
    batch_size: int = Field(512, ge=2, le=65536)
    lr_generator: float = Field(0.01, gt=0, le=10)
    lr_discriminator: float = Field(1e-4, gt=0, le=10)
    kappa: int = Field(16, ge=4, le=1024, description="Angles of the training radius functions.")
    use_discriminator: bool = True
    seed: int = Field(0, ge=0, le=2**63 - 1)
    n_calibration_hulls: int = Field(20, ge=1, le=10_000, description="Hulls drawn to calibrate the closing delta.")
    voxel_size_nm: float = Field(0.102, gt=0, le=100, description="Voxel size of the packing calibration.")
    checkpoint_every: int | None = Field(None, ge=1, description="Steps between checkpoints (default: the fitter's).")


class ModelCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lowres_segmentation_ids: list[str] = Field(min_length=1)
    highres_segmentation_ids: list[str] = Field(min_length=1)
    parameters: ModelParameters = Field(default_factory=ModelParameters)


class ModelPublic(BaseModel):
    id: str
    status: str
    job: JobPublic
    parameters: dict
    lowres_segmentation_ids: list[str]
    highres_segmentation_ids: list[str]
    curves: dict | None
    r_sphere_nm: float | None
    delta_nm: float | None
    packing: dict | None
    provenance: dict | None
    created_at: str
    completed_at: str | None
