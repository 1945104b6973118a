"""The /api/v1 router: one sub-router per resource, all behind the optional token."""

from fastapi import APIRouter, Depends

from app.api.deps import require_token
from app.api.routes import images, jobs, models, segmentations, twinsets

api_router = APIRouter(prefix="/api/v1", dependencies=[Depends(require_token)])
# jobs first: GET /jobs/{id} is the hot polling route and routes match in order
for module in (jobs, images, segmentations, models, twinsets):
    api_router.include_router(module.router)
