"""Helpers of the browser tests (api_tests/test_page.py): Debian's Chromium driven by Playwright.

The browser is the system one (``/usr/bin/chromium``, installed by
``scripts/install_browser.sh`` when missing); Playwright's own browser download is never
used. Screenshots go to ``test-artifacts/page/`` (gitignored), one per step, so that a
person can look at what the test saw.
"""

from __future__ import annotations

import io
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ARTIFACTS = REPO / "test-artifacts" / "page"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
INSTALL_SCRIPT = REPO / "scripts" / "install_browser.sh"


def ensure_browser_and_node_packages() -> None:
    """Run scripts/install_browser.sh (idempotent) unless Chromium and three.js are there."""
    if Path(CHROMIUM).exists() and (REPO / "node_modules" / "three" / "build" / "three.module.js").exists():
        return
    r = subprocess.run(["bash", str(INSTALL_SCRIPT)], cwd=REPO, capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise RuntimeError(f"scripts/install_browser.sh failed ({r.returncode}):\n"
                           f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")


def launch(playwright):
    """Headless Debian Chromium with the project's flags (no downloaded browser)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)


def artifact_path(name: str) -> Path:
    """``test-artifacts/page/<name>.png`` (the folder made)."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS / f"{name}.png"


def screenshot(page_or_locator, name: str) -> Path:
    """Save a PNG under test-artifacts/page/ (a whole page: full length) and return its path."""
    path = artifact_path(name)
    kwargs = {"full_page": True} if hasattr(page_or_locator, "goto") else {}
    page_or_locator.screenshot(path=str(path), **kwargs)
    return path


def tiff_file(directory: Path, name: str, image: np.ndarray, pixel_size_nm: float) -> Path:
    """``image`` written by stereotwin.synthetic.write_tiff (pixel size in its metadata)."""
    from stereotwin.synthetic import write_tiff

    return Path(write_tiff(Path(directory) / name, image, pixel_size_nm))


def non_background_fraction(png: bytes, background_rgb, tol: int = 12) -> float:
    """Fraction of pixels whose RGB differs from ``background_rgb`` by more than ``tol`` in
    any channel (``tol`` absorbs antialiasing and PNG colour rounding of a flat clear colour)."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    diff = np.abs(a - np.asarray(background_rgb, dtype=np.int16)[None, None, :]).max(axis=2)
    return float((diff > tol).mean())


class ConsoleLog:
    """Collects console errors and failed requests of a page (shown when a test fails)."""

    def __init__(self, page) -> None:
        self.lines: list[str] = []
        page.on("console", self._console)
        page.on("pageerror", lambda e: self.lines.append(f"pageerror: {e}"))
        page.on("requestfailed", lambda r: self.lines.append(f"requestfailed: {r.method} {r.url} {r.failure}"))

    def _console(self, message) -> None:
        if message.type in ("error", "warning"):
            self.lines.append(f"console.{message.type}: {message.text}")

    def __str__(self) -> str:
        return "\n".join(self.lines[-40:])


def scratch_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="stereotwin-page-"))


def remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
