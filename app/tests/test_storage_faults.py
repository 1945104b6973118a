"""A full or read-only data directory and lost files (issue 10 rows 7, 9, 11).

The faults are real: small tmpfs mounts the tests make (root or CAP_SYS_ADMIN; skipped
with the reason otherwise), remounted read-only where needed. Each test checks the status,
the problem type, and that nothing is left half-written: no temporary files, no rows
without files, no files without rows.
"""

import io
import subprocess

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.config import Settings
from app.main import create_app
from app.redact import redact_paths
from app.schema import artefacts, images
from app.storage import ArtefactStore, StorageFault

MiB = 1 << 20


@pytest.fixture
def tmpfs():
    """``tmpfs(path, size_bytes)`` mounts a fresh tmpfs at ``path``; unmounted afterwards."""
    mounted = []

    def mount(path, size_bytes: int):
        path.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {r.stderr.strip()}")
        mounted.append(path)
        return path

    yield mount
    for path in reversed(mounted):
        subprocess.run(["umount", "-l", str(path)], check=False)


def remount_read_only(path) -> None:
    subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True)


def fill(path, leave_bytes: int = 0) -> None:
    """Write a filler file until the filesystem of ``path`` has about ``leave_bytes`` free."""
    import shutil

    with open(path / "filler", "wb") as fh:
        try:
            while shutil.disk_usage(path).free > leave_bytes:
                fh.write(b"\0" * min(64 * 1024, max(4096, shutil.disk_usage(path).free - leave_bytes)))
                fh.flush()
        except OSError:
            pass


def files_under(path) -> list:
    return sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file() and p.name != "filler")


def png_bytes() -> bytes:
    from PIL import Image

    arr = (np.random.default_rng(3).random((64, 64)) * 200).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["code"] == code and body["type"].endswith(code)
    return body


def client_on(data_dir, tmp_path, **overrides) -> TestClient:
    """An app whose data directory is ``data_dir`` and whose database lies elsewhere."""
    settings = Settings(data_dir=data_dir, database_url=f"sqlite:///{tmp_path / 'db.sqlite'}", **overrides)
    return TestClient(create_app(settings), raise_server_exceptions=False)


def count_rows(c, table) -> int:
    with c.app.state.services.db.read() as conn:
        return conn.execute(select(func.count()).select_from(table)).scalar_one()


def test_upload_on_a_full_disk_is_507_and_leaves_nothing(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", 1 * MiB)
    with client_on(data, tmp_path, min_free_disk_bytes=0) as c:
        r = c.post("/api/v1/images", files={"file": ("big.tif", b"\x01" * (2 * MiB), "image/tiff")},
                   data={"kind": "lowres", "pixel_size_nm": "1.0"})
        body = problem(r, 507, "storage_full")
        assert "full" in body["detail"] and str(data) not in body["detail"]
        assert files_under(data) == []  # the partial upload is gone
        assert count_rows(c, images) == 0 and count_rows(c, artefacts) == 0
        # the service still works once space is back (nothing to clean up by hand)
        r = c.post("/api/v1/images", files={"file": ("ok.png", png_bytes(), "image/png")},
                   data={"kind": "lowres", "pixel_size_nm": "1.0"})
        assert r.status_code == 201, r.text
        assert count_rows(c, images) == 1 and count_rows(c, artefacts) == 2


def test_store_write_on_a_full_disk_removes_its_temporary_file(tmp_path, tmpfs):
    store = ArtefactStore(tmpfs(tmp_path / "store", 256 * 1024))
    with pytest.raises(StorageFault) as info:
        store.put_bytes(b"x" * MiB, suffix=".bin")
    assert info.value.full and str(store.root) not in str(info.value)
    assert files_under(store.root) == []
    source = tmp_path / "elsewhere.bin"  # another filesystem: the move falls back to a copy
    source.write_bytes(b"y" * MiB)
    with pytest.raises(StorageFault):
        store.put_file(source, suffix=".bin", move=True)
    assert source.read_bytes() == b"y" * MiB  # the source is kept when the copy fails
    assert files_under(store.root) == []
    small = store.put_bytes(b"z" * 1000, suffix=".bin")
    assert files_under(store.root) == [small.relpath]


def test_readiness_checks_the_free_space_floor(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", 4 * MiB)
    with client_on(data, tmp_path, min_free_disk_bytes=1 * MiB) as c:
        assert c.get("/readyz").status_code == 200
        fill(data, leave_bytes=512 * 1024)
        body = problem(c.get("/readyz"), 503, "not_ready")
        assert "low on space" in body["checks"]["data_dir"] and "floor 1.0 MiB" in body["checks"]["data_dir"]
        (data / "filler").unlink()
        assert c.get("/readyz").status_code == 200


def test_read_only_artefact_folder_is_503_and_not_ready(tmp_path, tmpfs):
    data = tmp_path / "data"
    art = tmpfs(data / "artefacts", 4 * MiB)
    with client_on(data, tmp_path, min_free_disk_bytes=0) as c:
        assert c.get("/readyz").status_code == 200
        remount_read_only(art)
        body = problem(c.get("/readyz"), 503, "not_ready")
        assert body["checks"]["data_dir"] == "artefacts not writable (EROFS)"
        r = c.post("/api/v1/images", files={"file": ("ok.png", png_bytes(), "image/png")},
                   data={"kind": "lowres", "pixel_size_nm": "1.0"})
        body = problem(r, 503, "storage_read_only")
        assert r.headers["retry-after"] == "60" and str(data) not in body["detail"]
        assert files_under(art) == []
        assert count_rows(c, images) == 0 and count_rows(c, artefacts) == 0


def test_database_on_a_full_disk_is_507_and_rolls_back(tmp_path, tmpfs):
    dbdir = tmpfs(tmp_path / "db", 2 * MiB)
    settings = Settings(data_dir=tmp_path / "data", database_url=f"sqlite:///{dbdir / 'st.db'}",
                        enable_test_jobs=True)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        first = c.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"]
        fill(dbdir)
        body = problem(c.post("/api/v1/jobs/noop", json={"count": 50}), 507, "database_full")
        assert "disk is full" in body["detail"]
        (dbdir / "filler").unlink()
        jobs = c.get("/api/v1/jobs").json()
        assert [j["id"] for j in jobs["data"]] == first  # none of the 50 half-inserted


def test_a_lost_file_is_410_and_logged(tmp_path, caplog):
    with client_on(tmp_path / "data", tmp_path) as c:
        image = c.post("/api/v1/images", files={"file": ("ok.png", png_bytes(), "image/png")},
                       data={"kind": "lowres", "pixel_size_nm": "1.0"}).json()
        assert c.get(image["file_url"]).status_code == 200
        with c.app.state.services.db.read() as conn:
            relpath = conn.execute(select(artefacts.c.relpath).where(
                artefacts.c.owner_id == image["id"], artefacts.c.name == "original")).scalar_one()
        (tmp_path / "data" / "artefacts" / relpath).unlink()
        with caplog.at_level("ERROR", logger="stereotwin.api"):
            body = problem(c.get(image["file_url"]), 410, "file_missing")
        assert "missing" in body["detail"] and "/" not in body["detail"].replace("/api/", "")
        assert any("missing from the store" in rec.getMessage() for rec in caplog.records)
        assert c.get(image["thumbnail_url"]).status_code == 200  # the other file is still served


def test_job_errors_never_show_server_paths(tmp_path):
    with client_on(tmp_path / "data", tmp_path, enable_test_jobs=True) as c:
        job_id = c.post("/api/v1/jobs/noop", json={"count": 1, "max_attempts": 1}).json()["data"][0]
        queue = c.app.state.services.queue
        lease = queue.claim("test-worker")
        stored = tmp_path / "data" / "artefacts" / "ab" / "art_0123456789abcdef.tif"
        queue.fail(lease, f"FileNotFoundError: [Errno 2] No such file or directory: '{stored}'", retryable=False)
        for body in (c.get(f"/api/v1/jobs/{job_id}").json(), c.get("/api/v1/jobs").json()["data"][0]):
            assert body["error"] == "FileNotFoundError: [Errno 2] No such file or directory: 'art_0123456789abcdef.tif'"
        stream = c.get(f"/api/v1/jobs/{job_id}/events").text
        assert str(tmp_path) not in stream and "art_0123456789abcdef.tif" in stream


@pytest.mark.parametrize("text, expected", [
    ("cannot read /srv/stereotwin/data/artefacts/ab/art_1.tif: truncated", "cannot read art_1.tif: truncated"),
    ("see PATCH /api/v1/segmentations/{id}", "see PATCH /api/v1/segmentations/{id}"),
    ("lowres/highres, nm/px, 1/sqrt(n)", "lowres/highres, nm/px, 1/sqrt(n)"),
    ("in /usr/lib/python3.11/site-packages/numpy/_core/fromnumeric.py line 3", "in fromnumeric.py line 3"),
])
def test_redact_paths(text, expected):
    assert redact_paths(text) == expected
