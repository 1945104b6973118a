"""The API process never imports torch (only the worker may), and app/ never imports worker/."""

import re
import subprocess
import sys
from pathlib import Path

APP = Path(__file__).resolve().parent.parent


def test_importing_the_api_does_not_import_torch():
    code = (
        "import sys, app.main, app.api.routes.models, app.api.routes.twinsets, app.serve; "
        "import stereotwin.intake, stereotwin.segmentation; "
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'stereotwin.hull', 'worker'))); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=APP.parent, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_app_sources_do_not_import_worker_or_torch():
    pattern = re.compile(r"^\s*(from|import)\s+(worker|torch|stereotwin\.hull|stereotwin\.twins)\b", re.M)
    offenders = [str(p) for p in APP.rglob("*.py") if "tests" not in p.parts and pattern.search(p.read_text())]
    assert offenders == []
