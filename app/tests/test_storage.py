"""Artefact files: atomic placement, SHA-256, no client names as paths."""

import hashlib
import os
import time

import pytest

from app.storage import ArtefactStore, record, sanitize_display_name


def test_put_bytes_is_atomic_and_hashed(tmp_path):
    store = ArtefactStore(tmp_path / "artefacts")
    data = b"x" * 100_000
    stored = store.put_bytes(data, suffix=".bin")
    assert stored.sha256 == hashlib.sha256(data).hexdigest() and stored.size_bytes == len(data)
    path = store.path(stored.relpath)
    assert path.read_bytes() == data and path.name == stored.artefact_id + ".bin"
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".tmp-")]


def test_failed_write_leaves_nothing(tmp_path):
    store = ArtefactStore(tmp_path / "artefacts")

    def chunks():
        yield b"abc"
        raise OSError("disk full")

    with pytest.raises(OSError):
        store.put_chunks(chunks(), suffix=".bin", artefact_id="art_fixed")
    assert not [p for p in store.root.rglob("*") if p.is_file() and store.tmp_dir not in p.parents]


def test_move_file_into_store(tmp_path):
    store = ArtefactStore(tmp_path / "artefacts")
    src = tmp_path / "upload.tmp"
    src.write_bytes(b"hello")
    stored = store.put_file(src, suffix=".tif", move=True)
    assert not src.exists() and store.path(stored.relpath).read_bytes() == b"hello"
    assert stored.sha256 == hashlib.sha256(b"hello").hexdigest()


def test_paths_cannot_leave_the_store(tmp_path):
    store = ArtefactStore(tmp_path / "artefacts")
    with pytest.raises(ValueError):
        store.path("../../etc/passwd")
    with pytest.raises(ValueError):
        store.put_bytes(b"x", suffix="/../x")


@pytest.mark.parametrize("name, expected", [
    ("../../etc/passwd", "passwd"),
    ("C:\\Users\\me\\scan 01.tif", "scan 01.tif"),
    ("", "upload"),
    (None, "upload"),
    ("a\x00b<script>.tif", "a_b_script_.tif"),
    ("...", "upload"),
])
def test_display_names_are_sanitised(name, expected):
    assert sanitize_display_name(name) == expected


def test_orphans_are_files_without_rows(tmp_path, db):
    store = ArtefactStore(tmp_path / "artefacts")
    kept = store.put_bytes(b"kept", suffix=".bin")
    orphan = store.put_bytes(b"orphan", suffix=".bin")
    with db.write() as conn:
        record(conn, kept, owner_type="test", owner_id="t1", name="kept", media_type="application/octet-stream")
    with db.read() as conn:
        assert store.orphans(conn) == [store.path(orphan.relpath)]
        assert store.remove_orphans(conn, older_than_s=3600) == []  # too young: maybe a running job's
        os.utime(store.path(orphan.relpath), (time.time() - 7200, time.time() - 7200))
        assert store.remove_orphans(conn, older_than_s=3600) == [store.path(orphan.relpath)]
    assert not store.path(orphan.relpath).exists() and store.path(kept.relpath).exists()
