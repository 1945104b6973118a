"""Latency of ``GET /api/v1/jobs/{id}`` under 50 concurrent clients while a worker writes progress.

Starts uvicorn (``app.main:app``, one process, httptools + uvloop, access log off as behind a
logging proxy) and one worker on a temporary SQLite data directory, enqueues a built-in
``noop`` job that writes a progress row every 10 ms, and measures latency as a client sees it:

* plain baseline: one ``httpx.Client``-style sequential client (``httpx.AsyncClient``),
  one request after another, as before;
* raw baseline: one keep-alive connection of the light client below, sequential;
* load (``--runs`` times, default 2): ``--clients`` (50) keep-alive HTTP/1.1 connections,
  closed loop (the next request as soon as the response is in), for ``--seconds`` after a
  short warm-up;
* paced: the same connections each polling once per 100 ms, as job pages do.

The load generator is a minimal asyncio raw-socket client (one ``asyncio.Protocol`` per
connection, the request bytes built once, ``Content-Length`` framing, timestamps from
``time.perf_counter_ns``) on uvloop: about 0.03 ms of CPU per request, against
1.3-1.7 ms for httpx, so that on this 2-core machine the service, not the client, is
what is measured (the CPU per request of both is printed). Only 127.0.0.1 is contacted.

Prints p50 / p99 / max side by side with their ratios to the plain baseline, the
progress-write rate achieved meanwhile, and whether the worst load run meets the budget
(p99 <= 50 ms), or by how much it misses it. Exit status: 0 (within or over budget; the
verdict is printed), 1 for errors (a non-200 reply, a server that does not start).

    python bench/bench_api.py [--clients 50] [--seconds 3] [--runs 2]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parent.parent
BUDGET_P99_MS = 50.0
HOST = "127.0.0.1"


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile (q in [0, 100])."""
    s = sorted(values)
    k = max(0, min(len(s) - 1, int(round(q / 100 * len(s) + 0.5)) - 1))
    return s[k]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tree_cpu_seconds(pid: int) -> float:
    """:func:`cpu_seconds` of a process and its live children (uvicorn ``--workers``)."""
    total = cpu_seconds(pid)
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            try:
                total += cpu_seconds(int(child))
            except FileNotFoundError:
                pass
    return total


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ plain baseline (httpx)
async def httpx_baseline(base: str, url: str, n: int) -> list[float]:
    """Latencies (ms) of ``n`` sequential GETs on one ``httpx.AsyncClient``."""
    lat: list[float] = []
    async with httpx.AsyncClient(base_url=base) as client:
        for _ in range(10):
            await client.get(url)  # warm up the connection and the route
        for _ in range(n):
            t0 = time.perf_counter_ns()
            r = await client.get(url)
            lat.append((time.perf_counter_ns() - t0) / 1e6)
            if r.status_code != 200:
                raise RuntimeError(f"GET {url} -> {r.status_code}")
    return lat


# ------------------------------------------------------------------ light load generator
class _Run:
    """Shared clock and results of one load run (all connections)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, measure_from_ns: int, stop_ns: int,
                 interval_ns: int, max_per_conn: int) -> None:
        self.loop = loop
        self.measure_from_ns = measure_from_ns
        self.stop_ns = stop_ns
        self.interval_ns = interval_ns
        self.max_per_conn = max_per_conn
        self.latencies_ns: list[int] = []
        self.total = 0  # requests including the warm-up
        self.error: BaseException | None = None
        self.active = 0
        self.finished = loop.create_future()

    def conn_done(self) -> None:
        self.active -= 1
        if self.active == 0 and not self.finished.done():
            self.finished.set_result(None)

    def fail(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc
        if not self.finished.done():
            self.finished.set_result(None)


class _KeepAliveConn(asyncio.Protocol):
    """One HTTP/1.1 keep-alive connection sending the same GET, one at a time."""

    def __init__(self, request: bytes) -> None:
        self.request = request
        self.transport: asyncio.Transport | None = None
        self.connected: asyncio.Future | None = None
        self.run: _Run | None = None
        self.buf = bytearray()
        self.need = -1  # bytes of the whole response once the head is parsed
        self.t0 = 0
        self.count = 0
        self.next_ns = 0

    def connection_made(self, transport) -> None:
        self.transport = transport
        transport.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connected.set_result(None)

    def connection_lost(self, exc) -> None:
        if self.run is not None and self.need != -2:
            self.run.fail(ConnectionError(f"connection closed by the server ({exc})"))

    def start(self, run: _Run, at_ns: int) -> None:
        self.run, self.count, self.next_ns = run, 0, at_ns
        run.active += 1
        self._schedule(at_ns)

    def _schedule(self, at_ns: int) -> None:
        delay = (at_ns - time.perf_counter_ns()) / 1e9
        if delay > 0:
            self.run.loop.call_later(delay, self._send)
        else:
            self._send()

    def _send(self) -> None:
        self.t0 = time.perf_counter_ns()
        self.transport.write(self.request)

    def data_received(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        if self.need < 0:
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(buf[:end]).lower()
            if not head.startswith(b"http/1.1 200"):
                self.run.fail(RuntimeError(f"unexpected reply: {bytes(buf[:200])!r}"))
                return
            i = head.find(b"\r\ncontent-length:")
            if i < 0:
                self.run.fail(RuntimeError("reply without Content-Length"))
                return
            j = head.find(b"\r\n", i + 2)
            self.need = end + 4 + int(head[i + 17:j if j > 0 else len(head)])
        if len(buf) < self.need:
            return
        t1 = time.perf_counter_ns()
        if len(buf) > self.need:
            self.run.fail(RuntimeError("more bytes than one response"))
            return
        buf.clear()
        self.need = -1
        run = self.run
        run.total += 1
        self.count += 1
        if self.t0 >= run.measure_from_ns:
            run.latencies_ns.append(t1 - self.t0)
        if t1 >= run.stop_ns or self.count >= run.max_per_conn:
            run.conn_done()
            return
        if run.interval_ns:
            self.next_ns += run.interval_ns
            self._schedule(self.next_ns)
        else:
            self._send()


async def _open(loop, port: int, request: bytes, n: int) -> list[_KeepAliveConn]:
    conns = []
    for _ in range(n):
        proto = _KeepAliveConn(request)
        proto.connected = loop.create_future()
        await loop.create_connection(lambda p=proto: p, HOST, port)
        await proto.connected
        conns.append(proto)
    return conns


async def raw_load(port: int, path: str, *, clients: int, seconds: float, warmup_s: float = 0.5,
                   interval_s: float = 0.0, max_per_conn: int = 1_000_000) -> tuple[list[float], int, float, float]:
    """Run ``clients`` keep-alive connections against ``GET path``.

    Closed loop when ``interval_s`` is 0, else each connection sends one request per
    ``interval_s`` (starts spread over one interval). Returns ``(latencies_ms of the
    requests started after the warm-up, total requests, measured seconds, client CPU s)``.
    """
    loop = asyncio.get_running_loop()
    request = f"GET {path} HTTP/1.1\r\nHost: {HOST}:{port}\r\nAccept: */*\r\n\r\n".encode()
    conns = await _open(loop, port, request, clients)
    try:
        cpu0 = time.process_time()
        t = time.perf_counter_ns()
        run = _Run(loop, measure_from_ns=t + int(warmup_s * 1e9), stop_ns=t + int((warmup_s + seconds) * 1e9),
                   interval_ns=int(interval_s * 1e9), max_per_conn=max_per_conn)
        for k, c in enumerate(conns):
            c.start(run, t + int(interval_s * 1e9 * k / clients))
        await asyncio.wait_for(run.finished, warmup_s + seconds + 30)
        measured_s = (time.perf_counter_ns() - run.measure_from_ns) / 1e9
        cpu = time.process_time() - cpu0
    finally:
        for c in conns:
            c.need = -2  # our close, not the server's
            c.transport.close()
    if run.error is not None:
        raise run.error
    return [x / 1e6 for x in run.latencies_ns], run.total, measured_s, cpu


def _new_loop() -> asyncio.AbstractEventLoop:
    try:  # the client's own overhead matters here: uvloop, as the server uses
        import uvloop

        return uvloop.new_event_loop()
    except ImportError:
        return asyncio.new_event_loop()


# ------------------------------------------------------------------ main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--seconds", type=float, default=3.0, help="measured seconds per load run (after 0.5 s warm-up)")
    p.add_argument("--runs", type=int, default=2, help="closed-loop load runs (the verdict takes the worst p99)")
    p.add_argument("--baseline-requests", type=int, default=400)
    p.add_argument("--api-workers", type=int, default=1, help="uvicorn worker processes (default 1, as app.serve)")
    p.add_argument("--access-log", action="store_true", help="keep uvicorn's access log on (default off)")
    p.add_argument("--paced-interval-ms", type=float, default=100.0,
                   help="paced run: each client polls once per interval (a UI-like poller); 0 skips it")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="stereotwin-bench-") as tmp:
        port = free_port()
        env = {**os.environ, "STEREOTWIN_DATA_DIR": tmp, "STEREOTWIN_ENABLE_TEST_JOBS": "true",
               "STEREOTWIN_LOG_LEVEL": "warning", "STEREOTWIN_POLL_SECONDS": "0.05",
               "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        cmd = [sys.executable, "-m", "uvicorn", "app.main:app", "--host", HOST, "--port", str(port),
               "--log-level", "warning", "--workers", str(args.api_workers)]
        cmd += [] if args.access_log else ["--no-access-log"]
        try:  # uvicorn[standard]: the C HTTP parser and event loop (uvicorn's "auto" picks them too)
            import httptools  # noqa: F401
            import uvloop  # noqa: F401

            cmd += ["--http", "httptools", "--loop", "uvloop"]
        except ImportError:
            print("note: httptools / uvloop missing (pip install 'uvicorn[standard]'); measuring h11 + asyncio")
        api_log = None
        if args.access_log:  # to a file, as a service's log would go, not to this terminal
            cmd[cmd.index("--log-level") + 1] = "info"
            api_log = open(Path(tmp) / "api.log", "w")
        api = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=api_log, stderr=api_log)
        worker = subprocess.Popen([sys.executable, "-m", "worker"], cwd=REPO, env=env)
        base = f"http://{HOST}:{port}"
        try:
            deadline = time.monotonic() + 30
            while True:
                try:
                    if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if api.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the API did not start")
                time.sleep(0.1)
            job_id = httpx.post(base + "/api/v1/jobs/noop", json={"sleep_s": 100, "progress_steps": 10000}).json()["data"][0]
            url = f"/api/v1/jobs/{job_id}"
            while httpx.get(base + url).json()["state"] != "running":
                time.sleep(0.05)
            seq0 = httpx.get(base + url).json()
            t_seq0 = time.perf_counter()
            plain = asyncio.run(httpx_baseline(base, url, args.baseline_requests))
            loop = _new_loop()
            try:
                raw_seq, _, _, _ = loop.run_until_complete(
                    raw_load(port, url, clients=1, seconds=60, warmup_s=0, max_per_conn=args.baseline_requests))
                runs = []
                for _ in range(args.runs):
                    api_cpu0 = tree_cpu_seconds(api.pid)
                    lat, total, secs, ccpu = loop.run_until_complete(
                        raw_load(port, url, clients=args.clients, seconds=args.seconds))
                    runs.append((lat, total, secs, ccpu, tree_cpu_seconds(api.pid) - api_cpu0))
                paced = None
                if args.paced_interval_ms > 0:
                    paced = loop.run_until_complete(
                        raw_load(port, url, clients=args.clients, seconds=args.seconds,
                                 interval_s=args.paced_interval_ms / 1000))
            finally:
                loop.close()
            seq1 = httpx.get(base + url).json()
            t_seq1 = time.perf_counter()
            httpx.post(base + url + "/cancel")
        finally:
            for proc in (worker, api):
                proc.send_signal(signal.SIGTERM)
            for proc in (worker, api):
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
            if api_log is not None:
                api_log.close()

    rate = (seq1["progress"] - seq0["progress"]) * 10000 / (t_seq1 - t_seq0)
    b50, b99 = percentile(plain, 50), percentile(plain, 99)
    print(f"GET /api/v1/jobs/{{id}} on {HOST}, uvicorn x{args.api_workers}, access log "
          f"{'on' if args.access_log else 'off'}, worker writing progress at {rate:.0f} rows/s, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end")
    print(f"{'':34s}{'p50 ms':>8s}{'p99 ms':>8s}{'max ms':>8s}{'requests':>9s}{'req/s':>7s}"
          f"{'p50/base':>9s}{'p99/base':>9s}")

    def row(name: str, lat: list[float], rps: float | None) -> None:
        l50, l99 = percentile(lat, 50), percentile(lat, 99)
        print(f"{name:34s}{l50:8.2f}{l99:8.2f}{max(lat):8.2f}{len(lat):9d}"
              f"{'' if rps is None else f'{rps:.0f}':>7s}{l50 / b50:9.2f}{l99 / b99:9.2f}")

    row("plain baseline (httpx, 1 client)", plain, None)
    row("raw baseline (1 connection)", raw_seq, None)
    for i, (lat, total, secs, ccpu, acpu) in enumerate(runs, 1):
        row(f"load run {i} ({args.clients} conns, closed loop)", lat, len(lat) / secs)
    if paced is not None:
        lat, _, secs, _ = paced
        row(f"paced ({args.clients} x 1 per {args.paced_interval_ms:.0f} ms)", lat, len(lat) / secs)
    for i, (lat, total, secs, ccpu, acpu) in enumerate(runs, 1):
        print(f"load run {i}: CPU per request: load client {1000 * ccpu / total:.3f} ms, API {1000 * acpu / total:.3f} ms "
              f"({total} requests incl. 0.5 s warm-up)")
    worst = max(percentile(lat, 99) for lat, *_ in runs)
    if worst <= BUDGET_P99_MS:
        print(f"budget p99 <= {BUDGET_P99_MS:.0f} ms under load: within (worst run p99 {worst:.1f} ms, "
              f"{BUDGET_P99_MS - worst:.1f} ms to spare)")
    else:
        print(f"budget p99 <= {BUDGET_P99_MS:.0f} ms under load: MISSED by {worst - BUDGET_P99_MS:.1f} ms "
              f"(worst run p99 {worst:.1f} ms, {worst / BUDGET_P99_MS:.2f} x the budget)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except Exception as exc:  # an error, not a verdict: non-zero
        print(f"bench_api: error: {exc!r}", file=sys.stderr)
        sys.exit(1)
