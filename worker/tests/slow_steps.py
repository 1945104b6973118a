"""Stand-ins for long science steps, importable by name in the worker's child processes."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from stereotwin.errors import StereoTwinError


def fake_twin(spec: dict) -> dict:
    """A task shaped like ``draw_twins``' (spec -> record, GLB in ``out_dir``), ``spec["sleep_s"]`` long."""
    time.sleep(spec.get("sleep_s", 0.0))
    value = float(np.random.default_rng(spec["twin_seed"]).uniform())
    name = f"twin_{spec['index']:04d}.glb"
    (Path(spec["out_dir"]) / name).write_bytes(f"mesh of twin {spec['index']}: {value}".encode())
    return {"index": spec["index"], "seed": spec["twin_seed"], "glb": name, "value": value, "pid": os.getpid()}


def slow_measurement(seconds: float, *, progress) -> str:
    """A step that reports once, then sleeps (one uninterruptible call, as a huge filter)."""
    progress(0.1, "started", milestone=True)
    time.sleep(seconds)
    return "finished"


def failing_measurement(kind: str, *, progress):
    """A step that raises what a science call can raise."""
    if kind == "memory":
        raise MemoryError("Unable to allocate 1.61 TiB for an array with shape (8000, 8000, 7000)")
    if kind == "kill":
        os.kill(os.getpid(), 9)
    raise ValueError(kind)


def slow_measure_image(path: str, pixel_size_nm: float, max_pixels: int, kind: str, parameters: dict, *, progress):
    """:func:`worker.handlers.segmentation.measure_image` as a segmentation that runs for a day."""
    progress(0.1, "segmenting (a very long filter)", milestone=True)
    time.sleep(24 * 3600)


def run_worker_with_slow_segmentation() -> None:
    """``python -m worker`` whose segmentations never end (``-c`` entry of the process tests)."""
    import sys

    import worker.handlers.segmentation as segmentation
    from worker.__main__ import main

    segmentation.measure_image = slow_measure_image
    sys.exit(main([]))


class StubbornInputError(StereoTwinError):
    """An input error whose ``__init__`` takes two arguments: it pickles, but does not unpickle."""

    code = "stubborn_input"

    def __init__(self, what: str, value: float) -> None:
        super().__init__(f"{what} = {value} cannot be used")


def stubborn_measurement(*, progress):
    raise StubbornInputError("smoothing_sigma_px", 1e7)
