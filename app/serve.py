"""``python -m app.serve``: the API and one worker on the embedded default.

Starts uvicorn (``app.main:app``, with the header-timeout protocol of
``app.api.timeouts``) and ``python -m worker`` as subprocesses sharing the
settings of the environment (default: SQLite and files under ``./data``). The schema
is migrated once here first, so the two never race on it. Ctrl-C or SIGTERM stops
both gracefully: each child gets one SIGTERM (the worker finishes its step and
releases its job; uvicorn drains its connections), and is killed only if it has not
stopped after ``--grace`` seconds. If either child dies, the other is stopped too and
the exit status is non-zero.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time

#: uvicorn's HTTP protocol with a header timeout (``STEREOTWIN_HEADER_TIMEOUT_SECONDS``).
HTTP_PROTOCOL = "app.api.timeouts:HeaderTimeoutProtocol"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.serve", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default=None, help="default STEREOTWIN_HOST (127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="default STEREOTWIN_PORT (8000)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--grace", type=float, default=30.0, help="seconds to wait for a graceful stop")
    args = parser.parse_args(argv)

    from app.core.config import Settings
    from app.services import Services

    settings = Settings()
    host = args.host or settings.host
    port = args.port or settings.port
    Services.open(settings).close()  # create directories, migrate

    # Own sessions: a terminal's Ctrl-C reaches only this process, which then sends
    # exactly one SIGTERM to each child (a second signal would make the worker quit at once).
    children: list[tuple[str, subprocess.Popen]] = [(
        "api",
        subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host", host, "--port", str(port),
                          "--http", HTTP_PROTOCOL, "--log-level", settings.log_level,
                          "--timeout-graceful-shutdown", str(int(args.grace))],
                         start_new_session=True),
    )]
    for i in range(args.workers):
        children.append((f"worker-{i}", subprocess.Popen([sys.executable, "-m", "worker"], start_new_session=True)))
    print(f"StereoTwin on http://{host}:{port}/ (docs: /docs), data in {settings.data_dir.resolve()}, "
          f"{args.workers} worker(s); Ctrl-C to stop", flush=True)

    stopping = False

    def on_signal(signum, _frame):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    status = 0
    while not stopping:
        for name, proc in children:
            if proc.poll() is not None:
                print(f"{name} exited with status {proc.returncode}; stopping the others", file=sys.stderr, flush=True)
                status = proc.returncode or 1
                stopping = True
                break
        else:
            time.sleep(0.2)

    for _, proc in children:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + args.grace
    for name, proc in children:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f"{name} did not stop within {args.grace} s; killing it", file=sys.stderr, flush=True)
            proc.kill()
            proc.wait()
    return status


if __name__ == "__main__":
    sys.exit(main())
