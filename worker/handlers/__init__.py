"""Job handlers by kind. Each is ``run(ctx: JobContext) -> JobOutcome``.

- ``segmentation``: segment a stored image (lowres or highres).
- ``fit``: fit the hull GAN and calibrate the sphere packing (imports torch).
- ``twinset``: draw digital twins from a fitted model.
- ``noop``: built-in test kind (sleep, progress, optional failures), only when
  ``STEREOTWIN_ENABLE_TEST_JOBS=true``; used by the api_tests and the bench.
"""

from __future__ import annotations


def default_handlers(settings) -> dict:
    from worker.handlers import fit, noop, segmentation, twinset

    handlers = {"segmentation": segmentation.run, "fit": fit.run, "twinset": twinset.run}
    if settings.enable_test_jobs:
        handlers["noop"] = noop.run
    return handlers
