"""Peak API memory while N clients upload 8000 x 8000 PNGs at once (issue 10, row 3).

Starts ``python -m app.serve --workers 0`` on 127.0.0.1 with a temporary data directory
(this checkout, and optionally a baseline checkout, e.g. ``git archive HEAD | tar -x -C
/tmp/old``, on the same machine one after the other), uploads ``--concurrency`` copies
of one synthetic 8000 x 8000 8-bit grey PNG (discs on a flat background, a few hundred
kB) at the same moment from as many threads, and prints the API process's peak resident
memory (``VmHWM`` from ``/proc/<pid>/status``: the kernel's exact high-water mark, not a
sampled one; psutil, where installed, also samples RSS every 20 ms) with the status
codes, and the latency of ``GET /healthz`` polled meanwhile (event-loop stalls). A
client that gets 503 (decode budget busy) waits ``Retry-After`` and tries
again, as a client should. Goal: peak under 2 GB whatever the concurrency.

    python bench/bench_upload_memory.py --concurrency 20
    python bench/bench_upload_memory.py --concurrency 20 --baseline-repo /tmp/old --baseline-concurrency 2

Loopback only; nothing leaves the machine. Linux only (``/proc``).
"""

from __future__ import annotations

import argparse
import collections
import io
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent


def synthetic_png(side_px: int) -> bytes:
    """An 8-bit grey PNG: bright discs (radius 80 px, every 400 px) on a flat background."""
    from PIL import Image

    row = np.arange(side_px) % 400 - 200
    disc = (row[:, None] ** 2 + row[None, :] ** 2) < 80 ** 2
    img = np.where(disc, 200, 40).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _status_kib(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def _api_pid(serve_pid: int, timeout_s: float = 30.0) -> int:
    """The uvicorn child of ``python -m app.serve``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        children = Path(f"/proc/{serve_pid}/task/{serve_pid}/children").read_text().split()
        for pid in map(int, children):
            if b"uvicorn" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return pid
        time.sleep(0.1)
    raise RuntimeError("no uvicorn child of app.serve")


class _Sampler(threading.Thread):
    """RSS samples every 20 ms with psutil (when installed), to cross-check VmHWM."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        try:
            import psutil
        except ImportError:
            self.proc = None
        else:
            self.proc = psutil.Process(pid)
        self.peak_bytes = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while self.proc is not None and not self.stop.is_set():
            self.peak_bytes = max(self.peak_bytes, self.proc.memory_info().rss)
            time.sleep(0.02)


class _Prober(threading.Thread):
    """``GET /healthz`` every 50 ms on one keep-alive connection: how long the event loop stalls."""

    def __init__(self, base: str) -> None:
        super().__init__(daemon=True)
        self.base = base
        self.latencies_s: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        with httpx.Client(base_url=self.base, timeout=60) as client:
            while not self.stop.is_set():
                t0 = time.perf_counter()
                client.get("/healthz")
                self.latencies_s.append(time.perf_counter() - t0)
                time.sleep(0.05)


def _upload(base: str, png: bytes, start: threading.Barrier) -> tuple[list[int], float]:
    statuses = []
    with httpx.Client(base_url=base, timeout=600) as client:
        start.wait()
        t0 = time.perf_counter()
        for _ in range(30):
            r = client.post("/api/v1/images", files={"file": ("field.png", png, "image/png")},
                            data={"kind": "lowres", "pixel_size_nm": "0.678"})
            statuses.append(r.status_code)
            if r.status_code != 503:
                break
            time.sleep(float(r.headers.get("retry-after", "1")))
    return statuses, time.perf_counter() - t0


def run_once(repo: Path, png: bytes, concurrency: int) -> dict:
    """Serve from ``repo``, upload ``concurrency`` PNGs at once, return the API's peak memory."""
    with tempfile.TemporaryDirectory(prefix="bench-upload-") as data_dir:
        port = _free_port()
        env = {**os.environ, "STEREOTWIN_DATA_DIR": data_dir, "STEREOTWIN_ENVIRONMENT": "development",
               "STEREOTWIN_LOG_LEVEL": "warning", "PYTHONPATH": str(repo)}
        env.pop("STEREOTWIN_API_TOKEN", None)
        serve = subprocess.Popen([sys.executable, "-m", "app.serve", "--workers", "0", "--port", str(port),
                                  "--grace", "10"], cwd=repo, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE)
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or serve.poll() is not None:
                    raise RuntimeError(f"{repo}: the API did not start: {serve.stderr.read()[-2000:]!r}")
                time.sleep(0.2)
            pid = _api_pid(serve.pid)
            idle_kib = _status_kib(pid, "VmRSS")
            sampler, prober = _Sampler(pid), _Prober(base)
            sampler.start()
            prober.start()
            start = threading.Barrier(concurrency)
            t0 = time.perf_counter()
            with ThreadPoolExecutor(concurrency) as pool:
                results = list(pool.map(lambda _: _upload(base, png, start), range(concurrency)))
            wall_s = time.perf_counter() - t0
            for thread in (sampler, prober):
                thread.stop.set()
                thread.join()
            peak_kib = _status_kib(pid, "VmHWM")
        finally:
            serve.terminate()
            try:
                serve.wait(timeout=30)
            except subprocess.TimeoutExpired:
                serve.kill()
                serve.wait()
    finals = collections.Counter(s[-1] for s, _ in results)
    retries = sum(s.count(503) for s, _ in results)
    return {"repo": str(repo), "concurrency": concurrency, "idle_mib": idle_kib / 1024, "peak_mib": peak_kib / 1024,
            "sampled_peak_mib": sampler.peak_bytes / 2**20 if sampler.proc else None,
            "final_status": dict(finals), "answers_503": retries, "wall_s": wall_s,
            "slowest_client_s": max(t for _, t in results),
            "healthz_p50_ms": 1e3 * float(np.median(prober.latencies_s)),
            "healthz_max_ms": 1e3 * max(prober.latencies_s)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--concurrency", type=int, default=20)
    p.add_argument("--side-px", type=int, default=8000)
    p.add_argument("--baseline-repo", type=Path, default=None,
                   help="another checkout to measure first (e.g. the code before the decode budget)")
    p.add_argument("--baseline-concurrency", type=int, default=2,
                   help="kept low: the code before the budget needs ~1.8 GB per concurrent upload")
    args = p.parse_args(argv)

    png = synthetic_png(args.side_px)
    print(f"image: {args.side_px} x {args.side_px} 8-bit grey PNG, {len(png) / 1024:.0f} KiB; "
          f"host: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}", flush=True)
    runs = []
    if args.baseline_repo is not None:
        runs.append(("baseline", run_once(args.baseline_repo.resolve(), png, args.baseline_concurrency)))
    runs.append(("this checkout", run_once(REPO, png, args.concurrency)))
    print(f"{'':14} {'clients':>7} {'idle MiB':>9} {'peak MiB':>9} {'sampled':>8} {'MiB/client':>10} "
          f"{'503s':>5} {'wall s':>7} {'healthz p50/max ms':>19}  final status")
    for name, r in runs:
        per_client = (r["peak_mib"] - r["idle_mib"]) / r["concurrency"]
        sampled = "-" if r["sampled_peak_mib"] is None else f"{r['sampled_peak_mib']:.0f}"
        print(f"{name:14} {r['concurrency']:>7} {r['idle_mib']:>9.0f} {r['peak_mib']:>9.0f} {sampled:>8} "
              f"{per_client:>10.0f} {r['answers_503']:>5} {r['wall_s']:>7.1f} "
              f"{r['healthz_p50_ms']:>9.1f} / {r['healthz_max_ms']:<7.0f}  {r['final_status']}")
    ours = runs[-1][1]
    ok = ours["peak_mib"] * 2**20 < 2e9 and set(ours["final_status"]) == {201}
    print(f"goal (peak < 2 GB = {2e9 / 2**20:.0f} MiB, every upload stored): {'met' if ok else 'MISSED'}")
    if len(runs) == 2:
        base = runs[0][1]
        ratio = ((base["peak_mib"] - base["idle_mib"]) / base["concurrency"]) / max(
            1e-9, (ours["peak_mib"] - ours["idle_mib"]) / ours["concurrency"])
        print(f"memory above idle per concurrent upload, baseline / this checkout: {ratio:.1f}x")
    return 0 if set(ours["final_status"]) == {201} else 1


if __name__ == "__main__":
    sys.exit(main())
