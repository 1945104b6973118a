"""Run a bench function on the current code and on the package as it was at a git commit.

Speed claims compare the code before and after a change side by side, in one run, on the
same machine state (docs/*.md). :func:`extract_package` writes ``stereotwin/`` of a commit
to a temporary folder (``git archive``); :func:`run_worker` runs ``python SCRIPT --worker
ARGS`` with that folder (or the working tree) first on ``PYTHONPATH`` and returns the JSON
the worker prints last. Rounds alternate old / new so that load changes hit both.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def extract_package(commit: str, dest: Path | None = None) -> Path:
    """``stereotwin/`` at ``commit`` under a new folder; returns the folder (for PYTHONPATH)."""
    dest = Path(tempfile.mkdtemp(prefix=f"stereotwin-{commit[:10]}-")) if dest is None else dest
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "stereotwin"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def run_worker(script: Path, args: list[str], package_root: Path | None = None,
               timeout_s: float | None = None) -> dict:
    """Run ``script --worker *args`` on ``package_root`` (default: the working tree).

    The worker must print one JSON object as its last line of stdout.
    """
    env = dict(os.environ)
    root = str(ROOT if package_root is None else package_root)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    env["STEREOTWIN_BENCH_ROOT"] = root
    out = subprocess.run([sys.executable, str(script), "--worker", *args], env=env,
                         capture_output=True, text=True, timeout=timeout_s, cwd=str(ROOT))
    if out.returncode:
        raise RuntimeError(f"worker failed ({out.returncode}):\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def worker_sys_path() -> None:
    """In a worker: import ``stereotwin`` from ``STEREOTWIN_BENCH_ROOT`` (set by run_worker)."""
    root = os.environ.get("STEREOTWIN_BENCH_ROOT")
    if root and sys.path[0] != root:
        sys.path.insert(0, root)
