"""Segmenter parameters are typed and bounded: bad values get 422 at POST, nothing is enqueued.

The bounds that restate the segmenter's own checks are compared with the science on a
small synthetic image, so that the API and the segmenter cannot drift apart.
"""

import json
import typing

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app import crud
from app.core.config import Settings
from app.main import create_app
from app.schema import images, jobs
from app.schemas import limits
from app.schemas.segmentations import (SEGMENTER_CONNECTIVITIES, SEGMENTER_MIN_EDGE_BAND_WIDTH_PX,
                                       SEGMENTER_MIN_STAR_RAYS, HighResSegmentationParameters,
                                       LowResSegmentationParameters)
from stereotwin.errors import ParameterError

LR = {"id": "img_lr", "kind": "lowres", "width": 512, "height": 384, "pixel_size_nm": 0.678}
HR = {"id": "img_hr", "kind": "highres", "width": 128, "height": 128, "pixel_size_nm": 0.102}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with TestClient(create_app(Settings(data_dir=tmp_path_factory.mktemp("params") / "data"))) as c:
        with c.app.state.services.db.write() as conn:
            for row in (LR, HR):
                conn.execute(images.insert().values(**row, display_name="x.tif", format="tiff", dtype="float32",
                                                    pixel_size_source="metadata", sha256="0" * 64, size_bytes=1,
                                                    created_at=crud.now()))
        yield c


def _queued(client) -> int:
    with client.app.state.services.db.read() as conn:
        return conn.execute(select(func.count()).select_from(jobs)).scalar_one()


def _post(client, image_id: str, parameters_json: str):
    """POST with the parameters as raw JSON text (NaN and Infinity are JSON to Python's parser)."""
    body = f'{{"image_id": "{image_id}", "parameters": {parameters_json}}}'
    return client.post("/api/v1/segmentations", content=body, headers={"content-type": "application/json"})


# the kind of bad values: huge, negative, NaN, infinite, wrong types, unknown names
BAD_LOWRES = [
    ('{"smoothing_sigma_px": 1e7}', "smoothing_sigma_px"),
    ('{"star_rays": 1000000000}', "star_rays"),
    ('{"local_background_nm": 1e12}', "local_background_nm"),
    ('{"min_area_nm2": -5}', "min_area_nm2"),
    ('{"solidity_min": NaN}', "solidity_min"),
    ('{"local_k_sigma": Infinity}', "local_k_sigma"),
    ('{"touch_k_sigma": -Infinity}', "touch_k_sigma"),
    ('{"star_rays": "256"}', "star_rays"),
    ('{"star_rays": 256.5}', "star_rays"),
    ('{"smoothing_sigma_px": true}', "smoothing_sigma_px"),
    ('{"fill_holes": "yes"}', "fill_holes"),
    ('{"connectivity": 3}', "connectivity"),
    ('{"polarity": "sideways"}', "polarity"),
    ('{"no_such_knob": 1}', "no_such_knob"),
]
# bounds that need the image: 512 x 384 px of 0.678 nm (extent 347 nm, sigma <= 32 px) and
# 128 x 128 px of 0.102 nm (sigma <= 16 px)
BAD_FOR_THIS_IMAGE = [
    ("img_lr", '{"local_background_nm": 400}', "local_background_nm"),
    ("img_lr", '{"background_sigma_nm": 400}', "background_sigma_nm"),
    ("img_lr", '{"min_area_nm2": 1e6}', "min_area_nm2"),
    ("img_hr", '{"smoothing_sigma_px": 20}', "smoothing_sigma_px"),
    ("img_hr", '{"lowpass_nm": 2.0}', "lowpass_nm"),
    ("img_lr", '{"edge_band_px": [4, -1]}', "edge_band_px"),
    ("img_lr", '{"edge_max_offset_px": 1000}', "edge_max_offset_px"),
    ("img_lr", '{"neighbour_gap_px": 500}', "neighbour_gap_px"),
    ("img_lr", '{"edge_psf_nm": 1e9}', "edge_psf_nm"),  # a kernel of 1.5e12 taps
    ("img_lr", '{"edge_psf_nm": 6.0}', "edge_psf_nm"),  # reach 24 nm = 35 px > 32 px
    ("img_hr", '{"edge": "thickness"}', "edge"),
    ("img_hr", '{"star_rays": 256}', "star_rays"),  # a low-resolution option
]


@pytest.mark.parametrize(("image_id", "parameters", "field"),
                         [("img_lr", p, f) for p, f in BAD_LOWRES] + BAD_FOR_THIS_IMAGE)
def test_bad_parameters_are_422_and_enqueue_nothing(client, image_id, parameters, field):
    before = _queued(client)
    r = _post(client, image_id, parameters)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert problem["type"] == "urn:stereotwin:problem:validation_error"
    assert [e["field"] for e in problem["errors"]] == [f"parameters.{field}"], problem
    assert field in problem["detail"]
    assert _queued(client) == before


def test_image_bounds_are_named_with_the_image(client):
    problem = _post(client, "img_hr", '{"smoothing_sigma_px": 20}').json()
    assert "16 px" in problem["detail"] and "128 x 128" in problem["detail"]
    assert LowResSegmentationParameters.model_validate({"local_background_nm": 400.0})  # no image: static bounds


@pytest.mark.parametrize(("image_id", "parameters"), [
    ("img_lr", {}), ("img_hr", {}), ("img_hr", {"edge": "local"}),
    ("img_lr", {"edge": "otsu", "edge_band_px": [-1, 4], "star_rays": 512, "connectivity": 1,
                "thickness_misfit_max": None, "smoothing_sigma_px": 2}),
])
def test_valid_parameters_are_stored_as_given(client, image_id, parameters):
    before = _queued(client)
    r = client.post("/api/v1/segmentations", json={"image_id": image_id, "parameters": parameters})
    assert r.status_code == 202, r.text
    assert r.json()["parameters"] == parameters  # what was asked; the rest is the segmenter's default
    assert _queued(client) == before + 1


def test_openapi_shows_the_typed_models(client):
    spec = client.get("/openapi.json").json()
    components = spec["components"]["schemas"]
    lowres, highres = components["LowResSegmentationParameters"], components["HighResSegmentationParameters"]
    assert lowres["additionalProperties"] is False and highres["additionalProperties"] is False
    assert len(lowres["properties"]) == 23 and len(highres["properties"]) == 11
    assert lowres["properties"]["star_rays"]["maximum"] == limits.MAX_STAR_RAYS
    assert lowres["properties"]["smoothing_sigma_px"]["maximum"] == limits.MAX_SMOOTHING_SIGMA_PX
    refs = {s["$ref"] for s in components["SegmentationCreate"]["properties"]["parameters"]["anyOf"]}
    assert refs == {"#/components/schemas/LowResSegmentationParameters",
                    "#/components/schemas/HighResSegmentationParameters"}
    served = client.get("/api/v1/segmentations/defaults").json()
    assert served["lowres"]["star_rays"] == lowres["properties"]["star_rays"]["default"]


# ------------------------------------------------------------------ the science agrees
def _image():
    yy, xx = np.mgrid[:64, :64]
    img = np.where((yy - 32) ** 2 + (xx - 32) ** 2 < 100, 0.4, 1.0).astype(np.float32)
    return img + np.random.default_rng(0).normal(0, 0.01, img.shape).astype(np.float32)


def _science_accepts(**parameters) -> bool:
    from stereotwin.segmentation import segment_lowres

    try:
        segment_lowres(_image(), 0.678, **parameters)
    except ParameterError:
        return False
    return True


def _choices(annotation) -> list:
    """The values of a Literal annotation (or of an optional one, with None)."""
    if typing.get_origin(annotation) is typing.Literal:
        return list(typing.get_args(annotation))
    if annotation is type(None):
        return [None]
    return [v for arg in typing.get_args(annotation) for v in _choices(arg)]


def test_the_restated_bounds_are_the_segmenters():
    low, width = SEGMENTER_MIN_STAR_RAYS, SEGMENTER_MIN_EDGE_BAND_WIDTH_PX
    assert _science_accepts(star_rays=low) and not _science_accepts(star_rays=low - 1)
    assert _science_accepts(edge_band_px=(0.0, width)) and not _science_accepts(edge_band_px=(0.0, 0.99 * width))
    assert all(_science_accepts(connectivity=c) for c in SEGMENTER_CONNECTIVITIES)
    assert not _science_accepts(connectivity=max(SEGMENTER_CONNECTIVITIES) + 1)
    for name in ("edge", "polarity", "thickness_model"):
        for value in _choices(LowResSegmentationParameters.model_fields[name].annotation):
            assert _science_accepts(**{name: value}), (name, value)
    assert not _science_accepts(solidity_min=1.01) and not _science_accepts(core_depth_frac=1.0)


def test_the_highres_choices_are_the_segmenters():
    from stereotwin.segmentation._highres import HR_EDGES

    assert tuple(_choices(HighResSegmentationParameters.model_fields["edge"].annotation)) == HR_EDGES
    defaults = HighResSegmentationParameters().model_dump(mode="json")
    from stereotwin.config import segmentation_defaults

    assert defaults == json.loads(json.dumps(segmentation_defaults("highres")))
