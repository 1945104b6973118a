"""ASGI application (``app.main:app``)."""

from fastapi import FastAPI

import stereotwin

app = FastAPI(title="StereoTwin", version=stereotwin.__version__)


@app.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}
