"""Every API default is the science's default, and the schemas restate no number."""

import ast
import inspect
import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.core.config import Settings
from app.main import create_app

SCHEMAS = Path(__file__).resolve().parent.parent / "schemas"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("defaults") / "data"))
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def components(client):
    return client.get("/openapi.json").json()["components"]["schemas"]


def _default(schema: dict, name: str):
    return schema["properties"][name].get("default")


def _signature_defaults(fn) -> dict:
    return {n: p.default for n, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def test_fit_defaults_are_fitconfigs(components):
    from stereotwin.hull import FitConfig

    science = FitConfig()
    params = components["ModelParameters"]
    for name in ("steps", "batch_size", "lr_generator", "lr_discriminator", "kappa", "use_discriminator", "seed",
                 "checkpoint_every"):
        assert _default(params, name) == getattr(science, name), name
    assert _default(params, "steps") == 6000  # the measured default (docs/hull.md), not the old 2000


def test_calibration_and_twin_defaults_are_the_signatures(components):
    from stereotwin.twins import calibrate_packing, draw_twins
    from stereotwin.twins.scenario import MAX_LENGTH_NM, MAX_N_SCALE

    calibration = _signature_defaults(calibrate_packing)
    params = components["ModelParameters"]
    assert _default(params, "n_calibration_hulls") == calibration["n_hulls"]
    assert _default(params, "voxel_size_nm") == calibration["voxel_size_nm"]
    create = components["TwinSetCreate"]
    assert _default(create, "voxel_size_nm") == _signature_defaults(draw_twins)["voxel_size_nm"]
    from stereotwin import pipeline

    twin_set = _signature_defaults(pipeline.draw_twin_set)
    assert _default(create, "count") == twin_set["count"] and _default(create, "seed") == twin_set["seed"]
    scenario = components["Scenario"]["properties"]
    numbers = {name: next(b for b in scenario[name]["anyOf"] if b.get("type") == "number")
               for name in ("n_scale", "r_sphere_nm", "delta_nm")}
    assert numbers["n_scale"]["maximum"] == MAX_N_SCALE
    assert numbers["r_sphere_nm"]["maximum"] == numbers["delta_nm"]["maximum"] == MAX_LENGTH_NM


def test_segmentation_defaults_are_the_segmenters_signatures(client):
    from stereotwin.segmentation import segment_highres, segment_lowres

    served = client.get("/api/v1/segmentations/defaults").json()
    for kind, fn in (("lowres", segment_lowres), ("highres", segment_highres)):
        assert served[kind] == json.loads(json.dumps(_signature_defaults(fn))), kind
    r = client.post("/api/v1/segmentations", json={"image_id": "img_nope", "parameters": {"edge": "local"}})
    assert r.status_code == 404  # the route still looks the image up first


def test_fit_bounds_follow_the_science(client):
    from stereotwin.config import FIT_KAPPA_MULTIPLE, FIT_MIN_BATCH_SIZE

    body = {"lowres_segmentation_ids": ["seg_a"], "highres_segmentation_ids": ["seg_b"]}
    for bad in ({"kappa": FIT_KAPPA_MULTIPLE + 2}, {"batch_size": FIT_MIN_BATCH_SIZE - 1}):
        r = client.post("/api/v1/models", json=body | {"parameters": bad})
        assert r.status_code == 422 and r.json()["errors"][0]["field"].endswith(next(iter(bad))), (bad, r.text)
    r = client.post("/api/v1/models", json=body | {"parameters": {"kappa": 2 * FIT_KAPPA_MULTIPLE}})
    assert r.status_code == 422 and "seg_a" in r.json()["detail"]  # valid parameters; the inputs are unknown


def _numbers_in_fields(path: Path) -> list[tuple[int, object]]:
    """Numeric literals in the arguments of Field(...) calls (0 and 1 are sign / count bounds)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Field":
            for arg in [*node.args, *(k.value for k in node.keywords)]:
                for sub in ast.walk(arg):
                    if isinstance(sub, ast.Constant) and type(sub.value) in (int, float) and sub.value not in (0, 1):
                        found.append((sub.lineno, sub.value))
    return found


def test_schemas_restate_no_number():
    offenders = {p.name: _numbers_in_fields(p) for p in SCHEMAS.glob("*.py") if p.name != "limits.py"}
    assert {k: v for k, v in offenders.items() if v} == {}
