"""A twin set's statistics (bootstrap intervals, KS to measured) come out of the API: in the
twin set's summary and in the CSV's companion metadata, with the CSV columns unchanged."""

import csv
import io
import re
import time
from urllib.parse import urljoin

import numpy as np
import pytest
from sqlalchemy import insert

from app.schema import jobs, models, twins, twinsets
from app.schemas.twinsets import DESCRIPTOR_FIELDS
from stereotwin.jsonable import to_jsonable
from stereotwin.twins.histograms import KEYS_3D, PROJECTION_KEYS
from stereotwin.twins.uncertainty import twinset_summary

from .test_api import is_problem, make_client


def _fake_twinset(db, ts_id: str, *, state: str = "succeeded", statistics: bool = True, n: int = 12) -> dict:
    """Rows as the twinset handler writes them, statistics from the science's own summary."""
    g = np.random.default_rng(0)
    records = []
    for i in range(n):
        v, a = float(g.lognormal(6, 0.3)), float(g.lognormal(5, 0.3))
        records.append({"index": i, "seed": 1000 + i, "volume_nm3": v, "surface_area_nm2": a,
                        "specific_surface_per_nm": a / v, "sphericity": float(g.uniform(0.8, 0.9)),
                        "area_nm2": float(g.normal(80, 5)), "circumference_nm": float(g.normal(33, 2)),
                        "d_min_nm": float(g.normal(9, 1)), "d_max_nm": float(g.normal(12, 1)),
                        "elongation": float(g.uniform(0.6, 0.9)), "n_spheres": 40})
    col = {k: np.array([r[k] for r in records]) for k in {**KEYS_3D, **PROJECTION_KEYS}}
    measured = {k: g.normal(np.mean(col[k]), np.std(col[k]) + 1e-3, 50) for k in PROJECTION_KEYS}
    stats = twinset_summary({k: col[k] for k in KEYS_3D}, packing_2d={k: col[k] for k in PROJECTION_KEYS},
                            measured_2d=measured, seed=3, resamples=200,
                            units={k: u for k, (_, u) in {**KEYS_3D, **PROJECTION_KEYS}.items()})
    summary = {"count": n, "packing": {"r_sphere_nm": 1.6, "delta_nm": 0.8}, "scenario": None,
               "projection_pixel_size_nm": 0.678, "figures": []}
    if statistics:
        summary["statistics"] = to_jsonable(stats)
    now = time.time()
    with db.write() as conn:
        for job_id in (f"job_fit_{ts_id}", f"job_{ts_id}"):
            conn.execute(insert(jobs).values(id=job_id, kind="noop", state=state, params={}, max_attempts=1,
                                             run_after=now, created_at=now, updated_at=now))
        conn.execute(insert(models).values(id=f"mdl_{ts_id}", parameters={}, job_id=f"job_fit_{ts_id}",
                                           created_at=now))
        conn.execute(insert(twinsets).values(id=ts_id, model_id=f"mdl_{ts_id}", count=n, seed=3, voxel_size_nm=0.102,
                                             scenario=None, job_id=f"job_{ts_id}", histograms={}, summary=summary,
                                             created_at=now, completed_at=now))
        conn.execute(insert(twins), [{"twinset_id": ts_id, "idx": r["index"], "seed": r["seed"], "record": r}
                                     for r in records])
    return {"records": records, "statistics": to_jsonable(stats)}


def test_summary_and_csv_metadata_carry_the_statistics(tmp_path):
    with make_client(tmp_path) as c:
        fake = _fake_twinset(c.app.state.services.db, "tws_stats")
        base = "/api/v1/twinsets/tws_stats"
        stats = c.get(base).json()["summary"]["statistics"]
        assert stats == fake["statistics"]
        vol = stats["descriptors_3d"]["volume_nm3"]
        mean = np.mean([r["volume_nm3"] for r in fake["records"]])
        assert vol["unit"] == "nm^3" and vol["mean"]["value"] == pytest.approx(mean, rel=1e-12)
        assert vol["mean"]["ci"][0] < mean < vol["mean"]["ci"][1]
        assert {"q25", "q50", "q75"} <= set(vol)
        ks = stats["projections"]["d_min_nm"]["ks"]["packing model"]
        assert 0 <= ks["statistic"] <= 1 and 0 <= ks["p_value"] <= 1 and len(ks["ci"]) == 2

        # the CSV keeps its columns; its Link header names the companion metadata
        r = c.get(f"{base}/descriptors.csv")
        assert r.status_code == 200
        rows = list(csv.DictReader(io.StringIO(r.text)))
        assert list(rows[0]) == list(DESCRIPTOR_FIELDS) and len(rows) == 12
        link = re.fullmatch(r'<([^>]+)>; rel="describedby"; type="application/csvm\+json"', r.headers["link"])
        assert link, r.headers["link"]
        meta_url = urljoin(str(r.request.url), link.group(1))
        assert meta_url.endswith(f"{base}/descriptors.csv-metadata.json")
        meta = c.get(meta_url)
        assert meta.status_code == 200 and meta.headers["content-type"].startswith("application/json")
        m = meta.json()
        assert m["@context"] == "http://www.w3.org/ns/csvw" and urljoin(meta_url, m["url"]) == str(r.request.url)
        cols = m["tableSchema"]["columns"]
        assert [col["name"] for col in cols] == list(DESCRIPTOR_FIELDS)
        assert m["tableSchema"]["primaryKey"] == "index"
        units = {k: u for k, (_, u) in {**KEYS_3D, **PROJECTION_KEYS}.items()}
        for col in cols:  # the schema's units are the science's
            if col["name"] in units:
                assert col["unit"] == units[col["name"]], col
            assert col["datatype"] == ("integer" if col["name"] in ("index", "seed") else "double")
        assert m["statistics"] == stats
        assert m["twinset"]["id"] == "tws_stats" and m["twinset"]["count"] == 12
        assert m["twinset"]["projection_pixel_size_nm"] == 0.678 and m["twinset"]["packing"]["r_sphere_nm"] == 1.6


def test_csv_metadata_of_old_unfinished_and_unknown_twin_sets(tmp_path):
    with make_client(tmp_path) as c:
        db = c.app.state.services.db
        _fake_twinset(db, "tws_old", statistics=False, n=3)
        assert c.get("/api/v1/twinsets/tws_old/descriptors.csv-metadata.json").json()["statistics"] is None
        _fake_twinset(db, "tws_running", state="running", n=3)
        is_problem(c.get("/api/v1/twinsets/tws_running/descriptors.csv-metadata.json"), 409)
        is_problem(c.get("/api/v1/twinsets/tws_nope/descriptors.csv-metadata.json"), 404)
