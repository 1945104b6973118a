"""The browser page (static/) in a real headless Chromium, against the live API and a worker.

The steps a scientist takes, in order (the tests of this module share one page and run in
file order; ``--dist loadfile`` keeps them in one process):

1. upload: a rejected file shows the API's problem ``detail``; the pixel size read from a
   fake TEM image (``stereotwin.synthetic``) is shown and can be edited before the upload;
   a high-resolution image is dropped on its zone;
2. review: the accepted-particle count is the API's; a rejected particle's reason shows on
   hover; a click excludes a particle and the API has it excluded; Enter / Space toggle one;
3. fit: a small fit (as api_tests/test_full_flow.py: small steps and batch) from the page,
   its progress bar fed by server-sent events reaching 100 %, the training curve drawn;
4. results: twins drawn, the histograms of histograms.json shown, the 3D viewer draws a
   twin (non-background pixels in a screenshot of its canvas);
5. jobs: cancel and retry from the jobs list;
6. the optional bearer token: asked for on the first 401, kept in sessionStorage, used for
   the event stream (fetch() streaming) and the images.

Screenshots of each step are written to test-artifacts/page/.
"""

from __future__ import annotations

import base64
import re
import time

import httpx
import pytest
from playwright.sync_api import sync_playwright

from api_tests.conftest import wait_job
from api_tests.images import HIGHRES_PARAMETERS, LOWRES_PIXEL_SIZE_NM, highres_particle_tiff
from api_tests.page_support import (ConsoleLog, artifact_path, ensure_browser_and_node_packages, launch,
                                    non_background_fraction, remove, scratch_dir, screenshot, tiff_file)


# Small fit settings, as the HTTP flow test uses (api_tests/test_full_flow.py): fast on 2 cores.
FIT_SETTINGS = {"steps": "40", "batch_size": "128", "n_calibration_hulls": "2", "voxel_size_nm": "0.4", "seed": "7"}
TWIN_SETTINGS = {"count": "2", "voxel_size_nm": "0.4", "seed": "3"}
EDITED_PIXEL_SIZE_NM = 0.68  # the user corrects 0.678 -> 0.68 before the upload (0.3 %: same particles)
VIEWER_BACKGROUND_RGB = (0xF3, 0xF4, 0xF6)  # static/js/viewer.js BACKGROUND
FIT_TIMEOUT_S = 600
SEG_TIMEOUT_S = 120


@pytest.fixture(scope="module")
def page_service(service_factory):
    """An API + one worker of its own, so that the page's jobs never wait behind other tests'."""
    return service_factory(workers=1)


@pytest.fixture(scope="module")
def browser():
    ensure_browser_and_node_packages()
    with sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()


@pytest.fixture(scope="module")
def files():
    from stereotwin.synthetic import render_lowres_scene

    d = scratch_dir()
    scene = render_lowres_scene(shape=(512, 512), n_particles=24, pixel_size_nm=LOWRES_PIXEL_SIZE_NM, seed=1)
    out = {
        "lowres": tiff_file(d, "field-of-particles.tif", scene.image, scene.pixel_size_nm),
        "notes": d / "notes.tif",
        "highres": d / "one-particle.tif",
    }
    out["notes"].write_bytes(b"this is not an image, just some words\n" * 20)
    out["highres"].write_bytes(highres_particle_tiff())
    yield out
    remove(d)


@pytest.fixture(scope="module")
def flow(page_service, browser):
    """The page (one tab for the steps 1-5) and what the steps learn, shared in file order."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000}, accept_downloads=True)
    page = context.new_page()
    log = ConsoleLog(page)
    page.goto(page_service.base_url + "/")
    page.wait_for_selector("body[data-ready='1']", timeout=20_000)
    state = {"page": page, "log": log, "api": page_service.client()}
    yield state
    state["api"].close()
    context.close()


def _need(flow, *keys):
    missing = [k for k in keys if k not in flow]
    if missing:
        pytest.fail(f"an earlier step of the page flow did not finish (no {missing}); see its failure above")


def test_page_is_served_with_its_modules(page_service):
    with page_service.client() as c:
        r = c.get("/")
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        assert '<script type="importmap">' in r.text and "/vendor/three/build/three.module.js" in r.text
        for path in ("/app.js", "/js/api.js", "/js/viewer.js", "/style.css"):
            assert c.get(path).status_code == 200, path


def test_rejected_file_shows_the_api_detail(flow, files):
    page, api = flow["page"], flow["api"]
    expected = api.post("/api/v1/images/probe", files={"file": ("notes.tif", files["notes"].read_bytes())})
    assert expected.status_code == 415
    detail = expected.json()["detail"]
    page.set_input_files("#file-lowres", str(files["notes"]))
    alert = page.locator("#upload-errors .error")
    alert.wait_for(timeout=10_000)
    assert "notes.tif was not accepted" in alert.inner_text()
    assert detail in alert.inner_text()  # the problem's own text, not a generic message
    assert page.locator("#pending .card").count() == 0  # nothing offered for upload
    screenshot(page, "01-rejected-file")


def test_pixel_size_is_shown_and_edited_before_upload(flow, files):
    page, api = flow["page"], flow["api"]
    before = api.get("/api/v1/images").json()["count"]
    page.set_input_files("#file-lowres", str(files["lowres"]))
    card = page.locator("#pending .card[data-name='field-of-particles.tif']")
    card.wait_for(timeout=10_000)
    px = card.locator("input.pixel-size")
    assert float(px.input_value()) == pytest.approx(LOWRES_PIXEL_SIZE_NM, rel=1e-6)  # read from the TIFF
    assert "read from the file" in card.locator(".pixel-source").inner_text()
    assert "512 × 512 px" in card.inner_text()
    assert api.get("/api/v1/images").json()["count"] == before  # the probe stored nothing
    screenshot(page, "02-pixel-size-probed")
    px.fill(str(EDITED_PIXEL_SIZE_NM))
    card.get_by_role("button", name="Upload and segment").click()
    image_card = page.locator("#images .card[data-kind='lowres']").first
    image_card.wait_for(timeout=30_000)
    image_id = image_card.get_attribute("data-image-id")
    image = api.get(f"/api/v1/images/{image_id}").json()
    assert image["pixel_size_source"] == "override" and image["pixel_size_nm"] == pytest.approx(EDITED_PIXEL_SIZE_NM)
    assert image["metadata_pixel_size_nm"] == pytest.approx(LOWRES_PIXEL_SIZE_NM)
    flow["lowres_image"] = image
    flow["lowres_seg"] = image_card.get_attribute("data-segmentation-id")


def test_highres_image_dropped_on_its_zone(flow, files):
    page, api = flow["page"], flow["api"]
    b64 = base64.b64encode(files["highres"].read_bytes()).decode()
    data_transfer = page.evaluate_handle(
        """([b64, name]) => {
            const bin = atob(b64); const bytes = new Uint8Array(bin.length);
            for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
            const dt = new DataTransfer();
            dt.items.add(new File([bytes], name, { type: 'image/tiff' }));
            return dt;
        }""", [b64, files["highres"].name])
    page.dispatch_event("#drop-highres", "drop", {"dataTransfer": data_transfer})
    card = page.locator("#pending .card[data-name='one-particle.tif']")
    card.wait_for(timeout=10_000)
    assert float(card.locator("input.pixel-size").input_value()) == pytest.approx(0.102, rel=1e-6)
    card.locator("summary").click()
    card.locator("textarea.seg-params").fill('{"edge": "local"}')  # images.HIGHRES_PARAMETERS
    assert HIGHRES_PARAMETERS == {"edge": "local"}
    card.get_by_role("button", name="Upload and segment").click()
    image_card = page.locator("#images .card[data-kind='highres']").first
    image_card.wait_for(timeout=30_000)
    image = api.get(f"/api/v1/images/{image_card.get_attribute('data-image-id')}").json()
    assert image["pixel_size_source"] == "metadata"  # not edited: not sent, the file's value kept
    flow["highres_seg"] = image_card.get_attribute("data-segmentation-id")


def _wait_segmentation(api, seg_id):
    seg = api.get(f"/api/v1/segmentations/{seg_id}").json()
    job = wait_job(api, seg["job"]["id"], timeout=SEG_TIMEOUT_S)
    assert job["state"] == "succeeded", job
    return api.get(f"/api/v1/segmentations/{seg_id}").json()


def test_review_shows_counts_reasons_and_saves_exclusion(flow):
    _need(flow, "lowres_seg")
    page, api = flow["page"], flow["api"]
    seg = _wait_segmentation(api, flow["lowres_seg"])
    # the page shows the finished low-resolution segmentation by itself
    page.wait_for_selector(f"#review-figure svg[data-segmentation-id='{seg['id']}']", timeout=20_000)
    accepted = [p["id"] for p in seg["particles"] if p["accepted"]]
    rejected = [p for p in seg["particles"] if not p["accepted"]]
    assert len(accepted) >= 3
    counts = page.locator("#review-counts")
    assert counts.inner_text() == f"{len(accepted)} of {len(seg['particles'])} particles accepted"
    assert page.locator("#review-figure .particle").count() == len(seg["particles"])
    if rejected:  # hover a rejected particle: its reason, in words
        p = rejected[0]
        page.hover(f"#review-figure [data-particle-id='{p['id']}']")
        tip = page.locator("#review-tooltip")
        tip.wait_for(state="visible", timeout=5_000)
        assert f"Particle {p['id']}: rejected" in tip.inner_text()
        reason_words = page.evaluate("(r) => import('/js/review.js').then((m) => m.reasonText(r))", p["reason"])
        assert reason_words in tip.inner_text() and reason_words
    print(f"particles with an edge offset shown: {_check_edge_offsets(page, seg)} of {len(seg['particles'])}")
    screenshot(page, "03-review")

    # click: exclude the first accepted particle; the count drops and the API has it
    victim = accepted[0]
    page.click(f"#review-figure [data-particle-id='{victim}']")
    page.wait_for_selector(f"#review-status[data-saved='{victim}']", timeout=10_000)
    expect_text = f"{len(accepted) - 1} of {len(seg['particles'])} particles accepted (1 changed by hand)"
    page.wait_for_function("(t) => document.getElementById('review-counts').textContent === t", arg=expect_text,
                           timeout=10_000)
    saved = api.get(f"/api/v1/segmentations/{seg['id']}").json()
    assert victim not in saved["accepted_ids"]
    by_id = {p["id"]: p for p in saved["particles"]}
    assert by_id[victim]["accepted"] is False and by_id[victim]["overridden"] is True
    assert page.get_attribute(f"#review-figure [data-particle-id='{victim}']", "aria-checked") == "false"
    page.hover(f"#review-figure [data-particle-id='{victim}']")
    page.wait_for_function("(t) => document.getElementById('review-tooltip').textContent.includes(t)",
                           arg=f"Particle {victim}: rejected, excluded by hand", timeout=5_000)

    # keyboard: Tab-focus another accepted particle, Enter excludes it, Space includes it again
    other = accepted[1]
    poly = page.locator(f"#review-figure [data-particle-id='{other}']")
    poly.focus()
    page.keyboard.press("Enter")
    page.wait_for_selector(f"#review-figure [data-particle-id='{other}'][aria-checked='false']", timeout=10_000)
    assert other not in api.get(f"/api/v1/segmentations/{seg['id']}").json()["accepted_ids"]
    page.locator(f"#review-figure [data-particle-id='{other}']").focus()
    page.keyboard.press(" ")
    page.wait_for_selector(f"#review-figure [data-particle-id='{other}'][aria-checked='true']", timeout=10_000)
    final = api.get(f"/api/v1/segmentations/{seg['id']}").json()
    assert other in final["accepted_ids"] and victim not in final["accepted_ids"]
    assert counts.inner_text().startswith(f"{len(accepted) - 1} of ")
    screenshot(page, "04-review-excluded")
    flow["excluded"] = victim
    flow["lowres_accepted"] = final["accepted_ids"]


EDGE_TEXT = re.compile(r"edge offset ([+−]?)(\d+\.\d\d) ± (\d+\.\d\d) px")


def _check_edge_offsets(page, seg):
    """Hover / focus text of a particle: its thickness-edge offset and uncertainty in px."""
    words = page.evaluate("() => import('/js/review.js').then((m) => [m.edgeText({edge_offset_px: 0.4261, "
                          "edge_uncertainty_px: 0.1}), m.edgeText({edge_offset_px: -1.5, edge_uncertainty_px: 0.25}), "
                          "m.edgeText({edge_offset_px: null, edge_uncertainty_px: null})])")
    assert words == ["edge offset +0.43 ± 0.10 px", "edge offset −1.50 ± 0.25 px", ""]
    with_edge = [p for p in seg["particles"] if p.get("edge_offset_px") is not None]
    assert with_edge, "the low-resolution default edge (thickness) reports an offset per particle"
    for p in with_edge[:2]:  # the API's own numbers, on hover and on keyboard focus
        for how in ("hover", "focus"):
            getattr(page, how)(f"#review-figure [data-particle-id='{p['id']}']")
            page.wait_for_function("(t) => document.getElementById('review-tooltip').textContent.startsWith(t)",
                                   arg=f"Particle {p['id']}:", timeout=5_000)
            m = EDGE_TEXT.search(page.inner_text("#review-tooltip"))
            assert m, page.inner_text("#review-tooltip")
            offset = (-1 if m.group(1) == "−" else 1) * float(m.group(2))
            assert offset == pytest.approx(p["edge_offset_px"], abs=0.0051)
            assert float(m.group(3)) == pytest.approx(p["edge_uncertainty_px"], abs=0.0051)
            label = page.get_attribute(f"#review-figure [data-particle-id='{p['id']}']", "aria-label")
            assert m.group(0) in label  # screen readers hear it too
    return len(with_edge)


def test_fit_from_the_page_progress_reaches_100(flow):
    _need(flow, "lowres_seg", "highres_seg", "excluded")
    page, api = flow["page"], flow["api"]
    _wait_segmentation(api, flow["highres_seg"])
    for kind, seg_id in (("lowres", flow["lowres_seg"]), ("highres", flow["highres_seg"])):
        box = page.locator(f"#fit-choice-{seg_id}")
        box.wait_for(timeout=20_000)
        assert box.is_checked(), f"{kind} segmentation {seg_id} is not chosen by default"
    details = page.locator("#fit-advanced")
    assert details.get_attribute("open") is None  # folded away
    # the defaults shown are the paper's (from the API's schema)
    assert page.input_value("#fit-param-batch_size") == "512" and page.input_value("#fit-param-lr_generator") == "0.01"
    assert page.input_value("#fit-param-kappa") == "16"
    page.click("#fit-advanced summary")
    for name, value in FIT_SETTINGS.items():
        page.fill(f"#fit-param-{name}", value)
    page.click("#fit-start")
    page.wait_for_selector("#fit-progress[data-model-id]", timeout=20_000)
    model_id = page.get_attribute("#fit-progress", "data-model-id")
    model = api.get(f"/api/v1/models/{model_id}").json()
    assert model["parameters"]["steps"] == 40 and model["parameters"]["batch_size"] == 128
    assert model["parameters"]["lr_generator"] == 0.01 and model["parameters"]["kappa"] == 16  # defaults kept
    assert model["lowres_segmentation_ids"] == [flow["lowres_seg"]]
    assert page.get_attribute("#fit-bar", "data-transport") == "eventsource"  # no token: EventSource
    # live progress before the end (every 10 steps of 40, then the calibration stages)
    page.wait_for_function("() => { const b = document.getElementById('fit-bar'); return b.value > 0 && b.value < 1; }",
                           timeout=FIT_TIMEOUT_S * 1000)
    screenshot(page, "05-fit-running")
    deadline = time.monotonic() + FIT_TIMEOUT_S
    while time.monotonic() < deadline:
        state = page.get_attribute("#fit-bar", "data-state")
        if state:
            break
        time.sleep(0.5)
    job = api.get(f"/api/v1/jobs/{model['job']['id']}").json()
    assert state == "succeeded", f"fit ended {state}: {job.get('error')}\n{flow['log']}"
    assert page.inner_text("#fit-text") == "100 %"
    assert float(page.eval_on_selector("#fit-bar", "b => b.value")) == 1.0
    # the training curves of the fitted model, drawn as a line
    page.wait_for_selector("#curve-plot[data-source='model'] svg polyline", timeout=10_000)
    n_points = int(page.get_attribute("#curve-plot svg", "data-points"))
    done = api.get(f"/api/v1/models/{model_id}").json()
    assert n_points == len(done["curves"]["total"]["values"]) > 1
    prov_lr = next(i for i in done["provenance"]["inputs"] if i["role"] == "lowres")
    assert flow["excluded"] not in prov_lr["particle_ids"]  # the exclusion made on the page reached the fit
    # the model's warnings in words next to r_sphere and delta (40 steps: below the default, so at least one)
    codes = [w["code"] for w in done["warnings"]]
    assert "fit_steps_below_default" in codes
    assert page.get_attribute("#model-summary", "data-warnings") == str(len(codes))
    assert page.eval_on_selector_all("#model-warnings li", "ls => ls.map(l => l.dataset.code)") == codes
    assert done["warnings"][codes.index("fit_steps_below_default")]["message"] in page.inner_text("#model-summary")
    screenshot(page, "06-fit-done")
    flow["model_id"] = model_id


def test_twins_histograms_figures_and_downloads(flow):
    _need(flow, "model_id")
    page, api = flow["page"], flow["api"]
    page.wait_for_selector(f"#twins-model option[value='{flow['model_id']}']", state="attached", timeout=10_000)
    page.select_option("#twins-model", flow["model_id"])
    page.click("#twins-advanced summary")
    for name, value in TWIN_SETTINGS.items():
        page.fill(f"#twins-param-{name}", value)
    page.click("#twins-start")
    page.wait_for_selector("#twins-progress[data-twinset-id]", timeout=20_000)
    ts_id = page.get_attribute("#twins-progress", "data-twinset-id")
    page.wait_for_selector("#twins-bar[data-state]", timeout=FIT_TIMEOUT_S * 1000)
    job = api.get(f"/api/v1/jobs/{api.get(f'/api/v1/twinsets/{ts_id}').json()['job']['id']}").json()
    assert job["state"] == "succeeded", f"twin set ended {job['state']}: {job.get('error')}"
    assert page.inner_text("#twins-text") == "100 %"
    page.wait_for_selector(f"#results-body[data-twinset-id='{ts_id}']", timeout=20_000)

    # the histograms are those of histograms.json, every series of each
    hist = api.get(f"/api/v1/twinsets/{ts_id}/histograms.json").json()
    groups = hist if not all("edges" in v for v in hist.values()) else {"histograms": hist}
    expected = {(g, k): sorted(h["series"]) for g, hs in groups.items() for k, h in hs.items()}
    assert expected
    page.wait_for_selector("#histograms figure.histogram", timeout=10_000)
    shown = page.eval_on_selector_all(
        "#histograms .hist-group",
        "gs => gs.flatMap(g => [...g.querySelectorAll('figure.histogram')].map(f => "
        "[g.dataset.group, f.dataset.key, [...f.querySelectorAll('g.series')].map(s => s.dataset.series).sort()]))")
    assert {(g, k): s for g, k, s in shown} == expected
    if "projections" in groups:  # measured vs hull vs packing, on the page
        legend = page.inner_text("#histograms [data-group='projections']")
        for name in ("measured", "hull model", "packing model"):
            assert name in legend
    # data rows: one per bin, the counts of the first series as in the JSON
    (g0, k0), names0 = next(iter(expected.items()))
    rows = page.eval_on_selector_all(
        f"#histograms [data-group='{g0}'] figure[data-key='{k0}'] table.histogram-data tbody tr",
        "rs => rs.map(r => [...r.cells].map(c => c.textContent))")
    h0 = groups[g0][k0]
    assert len(rows) == len(h0["edges"]) - 1
    first = sorted(h0["series"])[0]
    col = 2 + list(h0["series"]).index(first)
    assert [int(r[col]) for r in rows] == h0["series"][first]

    # figures (PNG) loaded
    ts = api.get(f"/api/v1/twinsets/{ts_id}").json()
    if ts["figures"]:
        page.wait_for_function("(n) => [...document.querySelectorAll('#figures img')].filter(i => i.complete && "
                               "i.naturalWidth > 0).length === n", arg=len(ts["figures"]), timeout=20_000)
    # download links: CSV, JSON, GLB, each fetching what the API serves
    links = page.eval_on_selector_all("#downloads a, #twin-glb", "as => as.map(a => a.getAttribute('href'))")
    for name in ("descriptors.csv", "descriptors.json", "histograms.json", "twins/0.glb"):
        assert f"/api/v1/twinsets/{ts_id}/{name}" in links, (name, links)
    with page.expect_download() as dl:
        page.click("#downloads a:has-text('descriptors (CSV)')")
    assert dl.value.suggested_filename.endswith(".csv")
    assert open(dl.value.path(), "rb").read() == api.get(f"/api/v1/twinsets/{ts_id}/descriptors.csv").content
    screenshot(page, "07-results")
    flow["twinset_id"] = ts_id


KS_TEXT = re.compile(r"^KS (\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\], p = (\S+)$")
UNITS_3D = {"volume_nm3": "nm³", "surface_area_nm2": "nm²", "specific_surface_per_nm": "1/nm", "sphericity": ""}


def _number(text: str) -> float:
    return float(text.replace("−", "-"))


def test_results_show_ks_and_intervals(flow):
    """Measured, hull and packing model together, each model with KS [interval] and p; the 3D
    descriptors with mean and quartiles and their 95 % intervals, in their units."""
    _need(flow, "twinset_id")
    page, api, ts_id = flow["page"], flow["api"], flow["twinset_id"]
    stats = api.get(f"/api/v1/twinsets/{ts_id}").json()["summary"]["statistics"]
    hist = api.get(f"/api/v1/twinsets/{ts_id}/histograms.json").json()
    assert stats["level"] == 0.95 and hist["projections"] and hist["descriptors_3d"]
    note = page.inner_text("#histograms-note")
    assert f"95 % bootstrap intervals (B = {stats['resamples']}" in note
    assert page.locator("#histograms-note .stat-warnings li").count() == len(stats["warnings"])
    for key, h in hist["projections"].items():
        fig = page.locator(f"#histograms [data-group='projections'] figure[data-key='{key}']")
        names = fig.locator("g.series").evaluate_all("gs => gs.map(g => g.dataset.series)")
        assert names == ["measured", "hull model", "packing model"], (key, names)
        # three colours and line styles: each series its own stroke
        strokes = fig.locator("g.series polyline.outline").evaluate_all(
            "ps => ps.map(p => getComputedStyle(p).stroke + ' ' + getComputedStyle(p).strokeDasharray)")
        assert len(set(strokes)) == 3, strokes
        for name in ("hull model", "packing model"):
            ks = h["ks"][name]
            assert ks == stats["projections"][key]["ks"][name]  # the histogram carries the summary's KS
            assert ks["statistic"] is not None and None not in ks["ci"], (key, name, ks)
            text = fig.locator(f".legend li[data-series='{name}'] .ks").inner_text()
            m = KS_TEXT.match(text)
            assert m, (key, name, text)
            d, lo, hi, p = float(m.group(1)), float(m.group(2)), float(m.group(3)), float(m.group(4))
            assert d == pytest.approx(ks["statistic"], abs=0.0051)
            assert (lo, hi) == (pytest.approx(ks["ci"][0], abs=0.0051), pytest.approx(ks["ci"][1], abs=0.0051))
            assert 0.0 <= lo <= hi <= 1.0
            assert p == pytest.approx(ks["p_value"], rel=0.051, abs=1e-12)
            # the same numbers in the folded KS table (screen readers: row and column headers)
            row = fig.locator(f"table.ks-table tbody tr:has(th:text-is('{name}'))")
            cells = row.locator("td").evaluate_all("cs => cs.map(c => c.textContent)")  # folded: not rendered
            assert cells[0] == m.group(1) and cells[1] == f"{m.group(2)} – {m.group(3)}" and cells[2] == m.group(4)
        assert "measured (n = " in fig.locator(".legend li[data-series='measured']").inner_text()
    for key, h in hist["descriptors_3d"].items():
        loc = stats["descriptors_3d"][key]
        fig = page.locator(f"#histograms [data-group='descriptors_3d'] figure[data-key='{key}']")
        table = fig.locator("table.location-table")
        caption = table.locator("caption").inner_text()
        header = table.locator("thead").inner_text()
        assert "95 % interval" in header
        if UNITS_3D[key]:
            assert f"({UNITS_3D[key]})" in caption and f"value ({UNITS_3D[key]})" in header, (caption, header)
        rows = table.locator("tbody tr").evaluate_all("rs => rs.map(r => [...r.cells].map(c => c.textContent))")
        assert [r[0] for r in rows] == ["mean", "lower quartile", "median", "upper quartile"]
        for (label, value, interval), stat in zip(rows, ("mean", "q25", "q50", "q75")):
            lo_text, hi_text = interval.split(" – ")
            for text, want in ((value, loc[stat]["value"]), (lo_text, loc[stat]["ci"][0]), (hi_text, loc[stat]["ci"][1])):
                rel = 5.1e-3 if "e" in text else 6e-4  # plots.fmt: 4 significant digits, 3 in exponent form
                assert _number(text) == pytest.approx(want, rel=rel), (key, label, text, want)
            assert _number(lo_text) <= _number(hi_text)
        # the mean, its interval and the quartiles drawn over the bars
        assert fig.locator("g.location line.mean").count() == 1 and fig.locator("g.location line.quartile").count() == 3
        assert fig.locator("g.location rect.mean-ci").count() == 1
    page.locator("#histograms").scroll_into_view_if_needed()
    screenshot(page.locator("#results-body"), "07b-results-statistics")


def test_3d_viewer_draws_the_twins(flow):
    _need(flow, "twinset_id")
    page, api, ts_id = flow["page"], flow["api"], flow["twinset_id"]
    # the 3D viewer: three.js from /vendor/three/ (the lead's mount in app/main.py)
    vendor = api.get("/vendor/three/build/three.module.js")
    assert vendor.status_code == 200, (
        "GET /vendor/three/build/three.module.js -> %d: app/main.py must mount node_modules/three/build at "
        "/vendor/three/build and node_modules/three/examples/jsm at /vendor/three/examples/jsm (docs/page.md)"
        % vendor.status_code)
    try:
        page.wait_for_selector("#viewer-status[data-shown='0']", timeout=30_000)
    except Exception:
        pytest.fail(f"viewer: {page.inner_text('#viewer-status')}\n{flow['log']}")
    canvas = page.locator("#viewer canvas")
    canvas.scroll_into_view_if_needed()
    png = canvas.screenshot(path=str(artifact_path("08-viewer-twin-0")))
    fraction = non_background_fraction(png, VIEWER_BACKGROUND_RGB)
    # The clear colour is flat, so an empty scene gives 0; the framed twin covers roughly
    # 5-10 % of the canvas (measured on these settings), so 2 % separates the two with margin.
    assert fraction > 0.02, f"the viewer drew nothing: {fraction:.4f} non-background\n{flow['log']}"
    assert int(page.get_attribute("#viewer canvas", "data-triangles")) > 100
    # picker: the next twin
    page.click("#twin-next")
    page.wait_for_selector("#viewer-status[data-shown='1']", timeout=30_000)
    assert page.input_value("#twin-picker") == "1"
    assert page.get_attribute("#twin-glb", "href") == f"/api/v1/twinsets/{ts_id}/twins/1.glb"
    png1 = canvas.screenshot(path=str(artifact_path("09-viewer-twin-1")))
    assert non_background_fraction(png1, VIEWER_BACKGROUND_RGB) > 0.02
    assert png1 != png  # another twin, another picture
    screenshot(page, "10-results-full")


def test_results_reopen_after_a_reload(flow):
    _need(flow, "twinset_id", "model_id")
    page, ts_id = flow["page"], flow["twinset_id"]
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=20_000)
    assert page.input_value("#twins-model") == flow["model_id"]
    page.wait_for_selector(f"#twinset-select option[value='{ts_id}']", state="attached", timeout=10_000)
    page.select_option("#twinset-select", ts_id)
    page.click("#twinset-show")
    page.wait_for_selector(f"#results-body[data-twinset-id='{ts_id}']", timeout=20_000)
    page.wait_for_selector("#histograms figure.histogram", timeout=10_000)
    # the uploads and their segmentations are listed again too
    assert page.locator("#images .card").count() == 2


def test_jobs_list_cancel_and_retry(flow, page_service):
    page, api = flow["page"], flow["api"]
    r = api.post("/api/v1/jobs/noop", json={"sleep_s": 6, "progress_steps": 12})
    assert r.status_code == 202, r.text
    job_id = r.json()["data"][0]
    row = page.locator(f"#jobs-table tr[data-job-id='{job_id}']")
    page.wait_for_selector(f"#jobs-table tr[data-job-id='{job_id}'][data-state='running']", timeout=30_000)
    assert "noop" in row.inner_text()
    screenshot(page.locator("#jobs"), "11-jobs-running")
    page.click(f"#jobs-table button[data-job-id='{job_id}'][data-action='cancel']")
    page.wait_for_selector(f"#jobs-table tr[data-job-id='{job_id}'][data-state='cancelled']", timeout=30_000)
    assert api.get(f"/api/v1/jobs/{job_id}").json()["state"] == "cancelled"
    page.click(f"#jobs-table button[data-job-id='{job_id}'][data-action='retry']")
    page.wait_for_selector(f"#jobs-table tr[data-job-id='{job_id}']:is([data-state='queued'], [data-state='running'], "
                           f"[data-state='succeeded'])", timeout=30_000)
    assert api.get(f"/api/v1/jobs/{job_id}").json()["state"] in ("queued", "running", "succeeded")
    screenshot(page.locator("#jobs"), "12-jobs-retried")
    job = wait_job(api, job_id, timeout=60)
    assert job["state"] == "succeeded"
    # it ran twice: the cancelled run and the retried one (the noop kind logs each execution)
    runs = [line for f in (page_service.data_dir / "noop-runs").glob("*.log")
            for line in f.read_text().splitlines() if line.startswith(job_id + " ")]
    assert len(runs) == 2, runs
    page.wait_for_selector(f"#jobs-table tr[data-job-id='{job_id}'][data-state='succeeded']", timeout=10_000)


def test_no_script_errors_in_the_flow(flow):
    # Failed resources are expected (the rejected file's 415 is logged by the browser as one);
    # an uncaught exception in the page's own code is not.
    errors = [line for line in flow["log"].lines if line.startswith("pageerror") or "Uncaught" in line]
    assert not errors, "\n".join(errors)


TOKEN = "page-test-token-1234"


def test_bearer_token_asked_once_and_kept(service_factory, browser, files):
    svc = service_factory(workers=1, STEREOTWIN_API_TOKEN=TOKEN)
    assert httpx.get(svc.base_url + "/api/v1/images").status_code == 401
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(svc.base_url + "/")
        dialog = page.locator("#token-dialog[open]")
        dialog.wait_for(timeout=15_000)
        assert "Authorization: Bearer" in page.inner_text("#token-reason")  # the API's 401 detail
        screenshot(page, "13-token-asked")
        page.fill("#token-input", "wrong-token")
        page.click("#token-ok")
        page.wait_for_function("() => /not valid/.test(document.getElementById('token-reason').textContent) && "
                               "document.getElementById('token-dialog').open", timeout=10_000)
        page.fill("#token-input", TOKEN)
        page.click("#token-ok")
        page.wait_for_selector("body[data-ready='1']", timeout=20_000)
        assert page.evaluate("() => sessionStorage.getItem('stereotwin.token')") == TOKEN
        assert page.inner_text("#auth-state") == "Access token set for this tab."

        page.set_input_files("#file-lowres", str(files["lowres"]))
        card = page.locator("#pending .card")
        card.wait_for(timeout=10_000)
        card.get_by_role("button", name="Upload and segment").click()
        image_card = page.locator("#images .card[data-kind='lowres']").first
        image_card.wait_for(timeout=30_000)
        # with a token the events come through fetch() streaming (EventSource sends no header)
        bar = image_card.locator("progress")
        assert bar.get_attribute("data-transport") == "fetch"
        image_card.locator("progress[data-state='succeeded']").wait_for(timeout=SEG_TIMEOUT_S * 1000)
        assert image_card.locator("output").inner_text() == "100 %"
        page.wait_for_selector("#review-figure svg .particle", timeout=20_000)
        # the thumbnail behind the outlines came through the token (a blob: URL)
        href = page.get_attribute("#review-figure svg image", "href")
        assert href.startswith("blob:")
        assert re.match(r"^\d+ of \d+ particles accepted$", page.inner_text("#review-counts"))
        screenshot(page, "14-token-review")
        # a reload keeps the token: no second question
        page.reload()
        page.wait_for_selector("body[data-ready='1']", timeout=20_000)
        assert page.locator("#token-dialog[open]").count() == 0
        assert page.locator("#images .card").count() == 1
    except Exception:
        print(log)
        raise
    finally:
        context.close()
