"""Fit loop: determinism, checkpoints, resume after a kill, the model artefact."""

import math
import pickle

import numpy as np
import pytest
import torch

from stereotwin.errors import ParameterError
from stereotwin.hull import (CheckpointMismatchError, FitCancelled, FitConfig, HullModel,
                             fit_hull_model)
from stereotwin.hull.harmonics import N_COEFFS
from stereotwin.hull.rotations import fibonacci_sphere
from stereotwin.radial import RadialSet


def _ellipses(n=200, seed=0) -> RadialSet:
    """Radius functions (px) of centred ellipses, semi-axes 14-22 px, random orientation."""
    rng = np.random.default_rng(seed)
    phi = 2 * np.pi * np.arange(1024) / 1024
    a = rng.uniform(16, 22, n)[:, None]
    b = a * rng.uniform(0.7, 1.0, n)[:, None]
    t = phi[None, :] - rng.uniform(0, np.pi, n)[:, None]
    r = a * b / np.sqrt((b * np.cos(t)) ** 2 + (a * np.sin(t)) ** 2)
    return RadialSet(ids=np.arange(1, n + 1), centres_px=np.zeros((n, 2)), radii_px=r,
                     pixel_size_nm=0.678)


# Small sizes keep the whole file at a few seconds; every code path of the full fit runs.
SMALL = dict(batch_size=64, critic_batch_size=32, critic_batches=2, critic_every=3, steps=12,
             checkpoint_every=4, progress_every=1, seed=7, device="cpu", ema_decay=0.0)


def _states_equal(m1: HullModel, m2: HullModel) -> bool:
    return all(torch.equal(m1.generator_state[k], m2.generator_state[k]) for k in m1.generator_state)


@pytest.fixture(scope="module")
def measured():
    return _ellipses()


@pytest.fixture(scope="module")
def reference(measured):
    seen = []
    model = fit_hull_model(measured, FitConfig(**SMALL), progress=seen.append)
    return model, seen


def test_progress_and_determinism(measured, reference):
    model, seen = reference
    assert [p.step for p in seen] == list(range(1, 13))
    p = seen[-1]
    assert p.total_steps == 12 and set(p.losses) == {"l1", "l2", "l3", "l4", "l5", "total", "critic"}
    assert math.isfinite(p.descriptor_distance) and 0 <= p.negative_radius_fraction <= 1
    again = fit_hull_model(measured, FitConfig(**SMALL))
    assert _states_equal(model, again) and model.curves == again.curves
    other = fit_hull_model(measured, FitConfig(**{**SMALL, "seed": 8}))
    assert not _states_equal(model, other)


def test_resume_after_crash_equals_uninterrupted(measured, reference, tmp_path):
    ck = tmp_path / "fit.ckpt"

    def crash(p):
        if p.step == 10:  # a kill between checkpoints: the last one is at step 8
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        fit_hull_model(measured, FitConfig(**SMALL), progress=crash, checkpoint_path=ck)
    assert torch.load(ck, weights_only=True)["step"] == 8
    resumed = fit_hull_model(measured, FitConfig(**SMALL), checkpoint_path=ck)
    assert resumed.provenance["resumed_from_step"] == 8
    assert _states_equal(resumed, reference[0])  # bit for bit
    assert resumed.curves == reference[0].curves


def test_should_stop_writes_checkpoint_and_resumes(measured, reference, tmp_path):
    ck = tmp_path / "fit.ckpt"
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] == 7  # before step 7 (index 6): not a checkpoint multiple

    with pytest.raises(FitCancelled) as exc:
        fit_hull_model(measured, FitConfig(**SMALL), checkpoint_path=ck, should_stop=stop)
    assert exc.value.step == 6 and torch.load(ck, weights_only=True)["step"] == 6
    # a fresh call in "another process": other device/checkpoint cadence fields are free
    resumed = fit_hull_model(measured, FitConfig(**{**SMALL, "checkpoint_every": 5}),
                             checkpoint_path=ck)
    assert _states_equal(resumed, reference[0]) and resumed.curves == reference[0].curves


def test_checkpoint_mismatch(measured, tmp_path):
    ck = tmp_path / "fit.ckpt"
    fit_hull_model(measured, FitConfig(**{**SMALL, "steps": 4}), checkpoint_path=ck)
    with pytest.raises(CheckpointMismatchError):
        fit_hull_model(measured, FitConfig(**{**SMALL, "steps": 4, "seed": 1}), checkpoint_path=ck)
    with pytest.raises(CheckpointMismatchError):
        fit_hull_model(_ellipses(seed=1), FitConfig(**{**SMALL, "steps": 4}), checkpoint_path=ck)


def test_config_roundtrip_and_validation():
    cfg = FitConfig(**SMALL)
    assert FitConfig.from_dict(cfg.to_dict()) == cfg
    d = FitConfig().to_dict()
    assert (d["batch_size"], d["lr_generator"], d["lr_discriminator"], d["critic_every"],
            d["critic_batches"], d["critic_batch_size"], d["kappa"]) == (512, 0.01, 1e-4, 10, 10, 256, 16)
    with pytest.raises(ParameterError):
        FitConfig(kappa=18)
    with pytest.raises(ParameterError):
        FitConfig.from_dict({"no_such_field": 1})
    with pytest.raises(ParameterError):
        fit_hull_model(RadialSet(ids=[1], centres_px=[[0, 0]], radii_px=np.ones((1, 1024))), cfg)


def test_without_discriminator(measured):
    model = fit_hull_model(measured, FitConfig(**{**SMALL, "use_discriminator": False}))
    assert model.curves["critic"] == [] and all(v == 0.0 for v in model.curves["l4"])


def test_separate_critic_batchnorm_is_deterministic(measured):
    cfg = FitConfig(**{**SMALL, "steps": 6, "critic_batchnorm": "separate"})
    a, b = fit_hull_model(measured, cfg), fit_hull_model(measured, cfg)
    assert _states_equal(a, b) and len(a.curves["critic"]) == 2


def test_model_artefact_roundtrip(reference, tmp_path):
    model = reference[0]
    path = tmp_path / "hull.pt"
    model.save(path)
    # plain content: loads with weights_only=True, and refuses arbitrary pickles
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "stereotwin.hull.model/1" and raw["pixel_size_nm"] == 0.678
    assert raw["provenance"]["seed"] == 7 and len(raw["provenance"]["measured_sha256"]) == 64
    a = HullModel.load(path)
    b = HullModel.load(path)
    c1 = a.sample_coefficients_nm(50, seed=3)
    assert c1.shape == (50, N_COEFFS) and c1.dtype == np.float64
    assert np.array_equal(c1, b.sample_coefficients_nm(50, seed=3))
    assert np.array_equal(c1, model.sample_coefficients_nm(50, seed=3))
    # eval-mode BatchNorm: a draw does not depend on the batch it is in (up to the rounding
    # of differently blocked matrix products, ~1e-16 relative)
    assert np.allclose(c1[:10], a.sample_coefficients_nm(10, seed=3), rtol=1e-12, atol=1e-12)
    assert np.allclose(c1, a.sample_coefficients_px(50, seed=3) * 0.678, rtol=1e-15)
    assert not np.array_equal(c1, a.sample_coefficients_nm(50, seed=4))
    dirs = fibonacci_sphere(40).numpy()
    r = a.radius_nm(c1[:3], dirs)
    assert r.shape == (3, 40)
    assert np.allclose(a.radius_fn(c1[0])(dirs.reshape(4, 10, 3)).reshape(-1), np.maximum(r[0], 0))
    assert a.volume_nm3(c1[:3]).shape == (3,)
    with open(tmp_path / "evil.pt", "wb") as fh:
        pickle.dump({"format": "stereotwin.hull.model/1", "x": object()}, fh, protocol=2)
    with pytest.raises(Exception):
        HullModel.load(tmp_path / "evil.pt")


def test_moving_average_model_resumes_exactly(measured, tmp_path):
    cfg = FitConfig(**{**SMALL, "ema_decay": 0.3})  # below the ramp from step 3 on
    full = fit_hull_model(measured, cfg)
    plain = fit_hull_model(measured, FitConfig(**SMALL))
    assert not _states_equal(full, plain)  # the artefact holds the average, not the last step
    ck = tmp_path / "fit.ckpt"

    def crash(p):
        if p.step == 10:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        fit_hull_model(measured, cfg, progress=crash, checkpoint_path=ck)
    assert _states_equal(fit_hull_model(measured, cfg, checkpoint_path=ck), full)
