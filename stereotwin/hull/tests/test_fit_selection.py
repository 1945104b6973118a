"""Moving-average BatchNorm statistics and fit selection on held-out measured particles."""

import numpy as np
import pytest
import torch

from stereotwin.hull import FitConfig, HullModel, fit_hull_model
from stereotwin.hull.fit import _Fit
from stereotwin.hull.harmonics import N_COEFFS, sh_index
from stereotwin.hull.networks import Generator, GroupedBatchNorm1d
from stereotwin.hull.selection import (SelectionReference, fit_and_select, holdout_split,
                                       recompute_batchnorm_statistics, select_best,
                                       selection_distance)
from stereotwin.hull.truth import true_projection_radius_functions
from stereotwin.radial import RadialSet

PX = 0.678
SMALL = dict(batch_size=64, critic_batch_size=32, critic_batches=2, critic_every=3, steps=12,
             checkpoint_every=4, progress_every=1, seed=7, device="cpu", ema_decay=0.3)


def _circles(n=120) -> RadialSet:
    """Discs whose radius (15 + 0.01 i px) names particle i in any rotated, resampled draw."""
    r = np.repeat((15.0 + 0.01 * np.arange(n))[:, None], 1024, axis=1)
    return RadialSet(ids=np.arange(1, n + 1), centres_px=np.zeros((n, 2)), radii_px=r,
                     pixel_size_nm=PX)


def _bn_inputs(gen: Generator, noise: torch.Tensor) -> list:
    """Inputs of the generator's BatchNorm layers in a training-mode pass (hooks)."""
    seen = []
    hooks = [m.register_forward_hook(lambda mod, args, out: seen.append(args[0].detach()))
             for m in gen.modules() if isinstance(m, GroupedBatchNorm1d)]
    with torch.no_grad():
        gen.train()(noise)
    for h in hooks:
        h.remove()
    return seen


def _bn_mismatch(state: dict) -> float:
    """Largest |running mean - population mean| / population sd over the BN channels."""
    gen = Generator()
    gen.load_state_dict(state)
    ref = _bn_inputs(gen, torch.randn(20_000, N_COEFFS, generator=torch.Generator().manual_seed(5)))
    bns = [m for m in gen.modules() if isinstance(m, GroupedBatchNorm1d)]
    err = 0.0
    for bn, x in zip(bns, ref):
        sd = x.std(0)
        err = max(err, float(((bn.running_mean - x.mean(0)).abs() / sd).max()),
                  float((bn.running_var.sqrt() / sd - 1).abs().max()))
    return err


def test_recomputed_statistics_are_those_of_the_weights():
    gen = Generator()
    torch.manual_seed(0)
    with torch.no_grad():
        for p in gen.parameters():
            p.add_(0.3 * torch.randn_like(p))
    state = gen.state_dict()
    # one batch: exactly that batch's statistics of each layer's input (unbiased variance)
    new = recompute_batchnorm_statistics(state, n_batches=1, batch_size=300, seed=11)
    noise = torch.randn(300, N_COEFFS, generator=torch.Generator().manual_seed(11))
    inputs = _bn_inputs(gen, noise)
    for i, x in zip((1, 4, 7), inputs):
        assert torch.allclose(new[f"net.{i}.running_mean"], x.mean(0), rtol=1e-5, atol=1e-6)
        assert torch.allclose(new[f"net.{i}.running_var"], x.var(0, unbiased=True), rtol=1e-4)
    for k in state:
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(new[k], state[k])  # parameters untouched


def test_averaged_generator_carries_statistics_of_its_weights(tmp_path):
    ck = tmp_path / "fit.ckpt"
    model = fit_hull_model(_circles(), FitConfig(**SMALL), checkpoint_path=ck)
    assert model.provenance["bn_statistics"] == "recomputed for the averaged weights"
    # 64 x 64 noise vectors: sampling error ~ 1/sqrt(4096) of an sd; allow 0.1
    assert _bn_mismatch(model.generator_state) < 0.1
    # the averaged buffers (the checkpoint's moving average, the former artefact) belong to
    # the same weights but are measurably off their statistics
    raw = torch.load(ck, weights_only=True)["generator_ema"]
    params = [k for k in raw if "running" not in k and "num_batches" not in k]
    assert all(torch.equal(raw[k], model.generator_state[k]) for k in params)
    assert _bn_mismatch(raw) > 0.3


def test_grouped_running_statistics_equal_separate_calls():
    torch.manual_seed(2)
    ours, ref = GroupedBatchNorm1d(5), torch.nn.BatchNorm1d(5)
    x = torch.randn(4 * 30, 5) * 3 + 2
    ours(x, groups=4)
    for i in range(4):
        ref(x[i * 30:(i + 1) * 30])
    assert torch.allclose(ours.running_mean, ref.running_mean, atol=1e-6)
    assert torch.allclose(ours.running_var, ref.running_var, rtol=1e-5)
    # cumulative average (momentum=None) as nn.BatchNorm1d's
    ours, ref = GroupedBatchNorm1d(5, momentum=None), torch.nn.BatchNorm1d(5, momentum=None)
    ours(x[:60], groups=2)
    ours(x[60:], groups=2)
    for i in range(4):
        ref(x[i * 30:(i + 1) * 30])
    assert torch.allclose(ours.running_mean, ref.running_mean, atol=1e-6)
    assert torch.allclose(ours.running_var, ref.running_var, rtol=1e-5)


def test_holdout_split():
    tr, ho = holdout_split(101, 0.2)
    assert ho.size == 20 and tr.size == 81 and np.intersect1d(tr, ho).size == 0
    assert np.array_equal(np.sort(np.concatenate([tr, ho])), np.arange(101))
    assert np.array_equal(holdout_split(101, 0.2)[1], ho)  # independent of any fit seed
    assert holdout_split(101, 0.0)[1].size == 0


def test_held_out_particles_are_never_used_for_training():
    measured = _circles()
    cfg = FitConfig(**{**SMALL, "steps": 6, "select_snapshots": True, "holdout_fraction": 0.25,
                       "select_every": 3, "select_n_model": 100})
    fit = _Fit(measured, cfg, torch.device("cpu"))
    assert fit.holdout_rows.size == 30
    assert np.intersect1d(fit.train_rows, fit.holdout_rows).size == 0
    drawn = fit._measured(3000).numpy()  # what the generator and critic steps draw
    rows = np.unique(np.round((drawn - 15.0) / 0.01).astype(int))
    assert np.allclose(drawn, drawn[:, :1], atol=1e-5)
    assert np.intersect1d(rows, fit.holdout_rows).size == 0
    assert np.array_equal(rows, fit.train_rows)  # every training particle is drawn
    # the fit does not see the held-out particles: changing them changes the selection
    # distance only, never the training curves
    a = fit_hull_model(measured, cfg)
    r2 = measured.radii_px.copy()
    r2[fit.holdout_rows] *= 1.5
    other = RadialSet(ids=measured.ids, centres_px=measured.centres_px, radii_px=r2,
                      pixel_size_nm=PX)
    b = fit_hull_model(other, cfg)
    sel_a, sel_b = a.provenance["selection"], b.provenance["selection"]
    assert sel_a["reference_rows"] == fit.holdout_rows.tolist() == sel_b["reference_rows"]
    assert sel_a["n_fit_particles"] == 90 and sel_a["n_reference"] == 30
    for k in ("l1", "l2", "l3", "l4", "l5", "critic"):
        assert a.curves[k] == b.curves[k]
    assert a.curves["selection_distance"] != b.curves["selection_distance"]
    assert [c["step"] for c in sel_a["candidates"]] == [3, 6]


def _fixed_hull_state(a00_px: float) -> dict:
    """A generator whose every hull is one ellipsoid-like body (last layer: bias only)."""
    gen = Generator()
    last = gen.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[sh_index(0, 0)] = a00_px
        last.bias[sh_index(2, 0)] = 0.25 * a00_px
        last.bias[sh_index(2, 2)] = 0.12 * a00_px
    return gen.state_dict()


def test_selection_picks_the_better_snapshot():
    good, bad = _fixed_hull_state(50.0), _fixed_hull_state(58.0)  # bad: 16 % larger hulls
    # "measured" particles: true projections (1024 angles, px) of the good model's hulls
    a_nm = HullModel(good, pixel_size_nm=PX, config={}, provenance={}).sample_coefficients_nm(
        150, seed=1)
    r = true_projection_radius_functions(a_nm, pixel_size_nm=PX, kappa=1024, seed=2,
                                         n_azimuth=512, n_theta=65) / PX
    measured = RadialSet(ids=np.arange(1, 151), centres_px=np.zeros((150, 2)), radii_px=r,
                         pixel_size_nm=PX)
    ref = SelectionReference(measured, np.arange(150))
    d_good = selection_distance(good, ref, n_model=300)
    d_bad = selection_distance(bad, ref, n_model=300)
    assert d_good["distance"] < 0.15 and d_bad["ks"]["area"] > 0.5
    # the fit's choice among recorded candidates: the smallest distance, not the last step
    cfg = FitConfig(**{**SMALL, "steps": 20, "select_snapshots": True, "holdout_fraction": 0.2,
                       "select_n_model": 300})
    fit = _Fit(measured, cfg, torch.device("cpu"))
    for step, state in ((10, bad), (15, good), (20, bad)):
        fit.step = step
        fit.ema = {k: v.clone() for k, v in state.items()}
        fit.evaluate_candidate()
    chosen, record = fit.final_state()
    assert record["chosen_step"] == 15 and record["n_reference"] == 30
    assert record["chosen_distance"] < record["last_step_distance"]
    assert torch.equal(chosen["net.9.bias"], good["net.9.bias"])
    # fits of several seeds: the smaller recorded distance wins
    m_bad = HullModel(bad, pixel_size_nm=PX, config={}, provenance={
        "measured_sha256": "x", "selection": {**record, "chosen_distance": 0.4}})
    m_good = HullModel(good, pixel_size_nm=PX, config={}, provenance={
        "measured_sha256": "x", "selection": {**record, "chosen_distance": 0.1}})
    best, dist = select_best([m_bad, m_good])
    assert best is m_good and dist == [0.4, 0.1]


def test_selection_resumes_bit_identically(tmp_path):
    measured = _circles()
    cfg = FitConfig(**{**SMALL, "select_snapshots": True, "select_every": 3,
                       "select_n_model": 100})
    full = fit_hull_model(measured, cfg)
    ck = tmp_path / "fit.ckpt"

    def crash(p):
        if p.step == 10:  # after the candidate at step 9, between checkpoints 8 and 12
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        fit_hull_model(measured, cfg, progress=crash, checkpoint_path=ck)
    resumed = fit_hull_model(measured, cfg, checkpoint_path=ck)
    assert resumed.provenance["resumed_from_step"] == 8
    assert all(torch.equal(full.generator_state[k], resumed.generator_state[k])
               for k in full.generator_state)
    assert resumed.curves == full.curves
    assert resumed.provenance["selection"] == full.provenance["selection"]
    assert full.curves["selection_step"] == [6, 9, 12]


def test_fit_and_select_over_seeds():
    measured = _circles()
    cfg = FitConfig(**{**SMALL, "steps": 4, "select_every": 2, "select_n_model": 100})
    best = fit_and_select(measured, cfg, seeds=[3, 4])
    rec = best.provenance["seed_selection"]
    assert rec["seeds"] == [3, 4] and len(rec["distances"]) == 2
    assert best.provenance["seed"] == rec["chosen_seed"]
    assert best.provenance["selection"]["chosen_distance"] == min(rec["distances"])
