from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

ImageKind = Literal["lowres", "highres"]


class ImagePublic(BaseModel):
    id: str
    kind: ImageKind
    display_name: str = Field(description="The client's file name, sanitised; for display only.")
    format: str
    width: int
    height: int
    dtype: str
    pixel_size_nm: float
    pixel_size_source: Literal["metadata", "override"]
    metadata_pixel_size_nm: float | None
    sha256: str
    size_bytes: int
    created_at: str
    file_url: str
    thumbnail_url: str


class ImageProbe(BaseModel):
    format: str
    width: int
    height: int
    dtype: str
    metadata_pixel_size_nm: float | None
    size_bytes: int
    sha256: str
