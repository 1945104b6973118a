"""Handler helpers: progress mapping of science reports, curve thinning, fit settings."""

from types import SimpleNamespace

from worker.handlers.fit import CALIBRATION_STAGES, StagedProgress, fit_config_kwargs, fraction_of, thin_curves


class FakeCtx:
    def __init__(self):
        self.reports = []

    def progress(self, fraction, message=None, **kw):
        self.reports.append((round(fraction, 6), message))

    def check(self):
        pass


def test_fraction_of_reads_dicts_and_objects():
    assert fraction_of({"stage": "bisection", "step": 3, "total": 6}) == (0.5, "bisection 3/6")
    assert fraction_of({"done": 1, "total": 4})[0] == 0.25
    assert fraction_of(SimpleNamespace(step=5, total_steps=10))[0] == 0.5
    assert fraction_of(0.3) == (0.3, None)
    assert fraction_of({"stage": "start"})[0] is None


def test_staged_progress_is_monotonic_across_stages():
    ctx = FakeCtx()
    p = StagedProgress(ctx, 0.8, 1.0, CALIBRATION_STAGES, "calibrating")
    for report in ({"stage": "packing", "step": 1, "total": 2}, {"stage": "packing", "step": 2, "total": 2},
                   {"stage": "bisection", "step": 1, "total": 4}, {"stage": "bisection", "step": 4, "total": 4}):
        p(report)
    values = [v for v, _ in ctx.reports]
    assert values == sorted(values) and values[-1] == 1.0 and values[0] > 0.8
    # packing ends at a quarter of the share: 0.8 + 0.2 * 0.25
    assert values[1] == 0.85


def test_thin_curves_keeps_ends_and_bounds_length():
    curves = thin_curves({"l1": list(range(2000)), "empty": []}, max_points=100)
    assert list(curves) == ["l1"]
    assert len(curves["l1"]["index"]) <= 100 and curves["l1"]["index"][0] == 0 and curves["l1"]["index"][-1] == 1999
    assert curves["l1"]["values"] == curves["l1"]["index"]


def test_fit_config_takes_only_fit_fields():
    params = {"steps": 10, "batch_size": 64, "n_calibration_hulls": 3, "voxel_size_nm": 0.2, "checkpoint_every": None}
    assert fit_config_kwargs(params) == {"steps": 10, "batch_size": 64}
