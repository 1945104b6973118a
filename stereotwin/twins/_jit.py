"""One lock around the compiled (numba) kernels of the twins.

Two threads making the first calls of these kernels at once (a twin set drawn in a
``ThreadPoolExecutor``) produced wrong twins about every other fresh process: a GLB volume
of 1.31x or 0.03x the twin's voxel volume, reproduced in 6 of 12 runs and in none of 6
once the kernels had been called from one thread first (docs/twins.md, "Threads"). The
kernels run one at a time across threads; processes, which the service uses, each have
their own.
"""

import threading

KERNEL_LOCK = threading.Lock()
