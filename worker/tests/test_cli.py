"""``python -m worker --check``: the container health check."""

import os
import subprocess
import sys
from pathlib import Path

from app.core.db import Database
from app.schema import migrate

REPO = Path(__file__).resolve().parents[2]


def check(data_dir: Path, **settings: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "STEREOTWIN_DATA_DIR": str(data_dir), "PYTHONPATH": str(REPO), **settings}
    return subprocess.run([sys.executable, "-m", "worker", "--check"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


def test_check_fails_without_schema_and_passes_after_migration(tmp_path):
    r = check(tmp_path)
    assert r.returncode == 1 and "schema: version 0" in r.stderr and "artefacts not writable" in r.stderr
    (tmp_path / "tmp").mkdir()
    (tmp_path / "artefacts").mkdir()
    (tmp_path / "checkpoints").mkdir()
    migrate(Database(f"sqlite:///{tmp_path / 'stereotwin.db'}"))
    r = check(tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "ok"


def test_check_fails_below_the_free_space_floor(tmp_path):
    # the same readiness checks as GET /readyz, free-space floor included
    migrate(Database(f"sqlite:///{tmp_path / 'stereotwin.db'}"))
    (tmp_path / "tmp").mkdir()
    (tmp_path / "artefacts").mkdir()
    (tmp_path / "checkpoints").mkdir()
    r = check(tmp_path, STEREOTWIN_MIN_FREE_DISK_BYTES=str(2**62))
    assert r.returncode == 1 and "free" in r.stderr
