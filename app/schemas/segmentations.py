from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobPublic


class SegmentationCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    image_id: str
    parameters: dict = Field(
        default_factory=dict,
        description="Keyword arguments of stereotwin.segmentation.segment_lowres (lowres images) or "
                    "segment_highres (highres images); what is left out takes the segmenter's default "
                    "(GET /api/v1/segmentations/defaults lists them).",
    )


class SegmentationDefaults(BaseModel):
    """The segmenters' keyword defaults, read from their signatures (stereotwin.config)."""

    lowres: dict = Field(description="stereotwin.segmentation.segment_lowres")
    highres: dict = Field(description="stereotwin.segmentation.segment_highres")


class SegmentationOverride(BaseModel):
    model_config = ConfigDict(extra="forbid")

    include: list[int] = Field(default_factory=list, description="Particle ids to accept.")
    exclude: list[int] = Field(default_factory=list, description="Particle ids to reject.")


class ParticlePublic(BaseModel):
    id: int
    accepted: bool = Field(description="The effective decision (the override if any, else the segmenter's).")
    auto_accepted: bool
    overridden: bool
    reason: str | None
    centroid_px: list[float] = Field(description="[row, col] in pixels.")
    area_nm2: float
    edge_offset_px: float | None = Field(
        None, description="Thickness edge: outward offset of the outline from the Otsu edge, pixels.")
    edge_uncertainty_px: float | None = Field(
        None, description="Thickness edge: standard error of that offset, pixels.")
    radius_function_nm: list[float] | None = Field(None, description="r(phi_i) at kappa = 128 angles, nm.")
    descriptors: dict | None = Field(None, description="2D descriptors in nm (stereotwin.descriptors2d.describe_nm).")


class SegmentationPublic(BaseModel):
    id: str
    image_id: str
    kind: str
    status: str
    parameters: dict
    job: JobPublic
    summary: dict | None
    r_sphere_nm: float | None = Field(None, description="High-resolution images: sphere radius from the outline.")
    roughness: float | None = Field(None, description="High-resolution images: outline roughness gamma_O.")
    warnings: list[dict] = Field(
        default_factory=list,
        description="The segmenter's notes (e.g. a high-resolution main particle used although not "
                    "star-shaped), each with 'code', 'message' and its numbers (summary.warnings).")
    particles: list[ParticlePublic] | None = None
    accepted_ids: list[int] | None = None
    overlay_url: str
    provenance: dict | None
    created_at: str
    completed_at: str | None
