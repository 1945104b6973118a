"""Child processes that cannot outlive the worker, and a way to stop them at once.

A worker killed with ``kill -9`` runs no cleanup, so its children must learn of its death
from the kernel: :func:`die_with_parent` asks Linux (``prctl(PR_SET_PDEATHSIG, SIGKILL)``)
to kill the calling process when its parent exits. Children are started through the
``forkserver`` context (:func:`context`): a clean single-threaded server, itself a child
of the worker that exits when the worker's end of its pipe closes, forks them, so a
child's parent is the server and the chain worker -> server -> child unwinds within
milliseconds of the kill (:func:`init_child`: a child must not hold that pipe itself).
``forkserver`` also avoids forking a worker that may hold torch threads (as ``spawn``
would, but without re-importing numpy and scipy for every child: the server preloads
the science once per worker process, at its first killable step).

On other systems :func:`die_with_parent` does nothing; there the children of a killed
worker finish their task and exit when they find their parent gone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
from multiprocessing.context import BaseContext

PR_SET_PDEATHSIG = 1
#: Modules the fork server imports once, so that forked children start in milliseconds.
PRELOAD = ["numpy", "scipy.ndimage", "PIL.Image", "skimage.filters", "skimage.measure", "skimage.morphology",
           "skimage.transform", "skimage.exposure", "skimage.draw", "stereotwin.intake", "stereotwin.radial",
           "stereotwin.descriptors2d", "stereotwin.pipeline", "stereotwin.segmentation",
           "stereotwin.twins.twinset", "worker.procs", "worker.child", "worker.twinpool",
           "worker.handlers.segmentation"]

_context: BaseContext | None = None


def context() -> BaseContext:
    """The multiprocessing context of the worker's children (``forkserver``, preloaded)."""
    global _context
    if _context is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _context = ctx
    return _context


def init_child() -> None:
    """First call in every child: die with the fork server, and let it die with the worker.

    A forked child inherits the write end of the fork server's "alive" pipe (so that
    children could start children themselves); while any child holds it the server never
    sees the worker's end close, and a child that waits for the server's death would wait
    for ever. Our children start none, so they close it.
    """
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    fd = getattr(server, "_forkserver_alive_fd", None)
    if fd is not None:
        os.close(fd)
        server._forkserver_alive_fd = None
    die_with_parent()


def die_with_parent() -> bool:
    """Have the kernel send SIGKILL to this process when its parent exits (Linux only).

    Returns
    -------
    bool
        True when the request was accepted. If the parent died before the request, the
        process exits at once (its parent is then ``init`` or a subreaper).
    """
    if not sys.platform.startswith("linux"):
        return False
    parent = os.getppid()
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        return False
    if parent == 1 or os.getppid() != parent:  # the parent was gone before the request
        os._exit(1)
    return True
