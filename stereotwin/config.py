"""The science's defaults and validity bounds, in one torch-free place.

Pure Python, no third-party import: the API (which never imports torch, ``stereotwin.hull``
or ``stereotwin.twins``; ``app/tests/test_layering.py``) builds its parameter schemas from
these values, and the science uses the same ones (:class:`stereotwin.hull.FitConfig` takes
its field defaults from :data:`FIT_DEFAULTS`), so a default is stated once. The defaults of
the segmenters are their signatures (:func:`segmentation_defaults` reads them).

``app/tests/test_defaults.py`` checks every API default against ``FitConfig()``, the
signatures of :func:`stereotwin.twins.calibrate_packing` and
:func:`stereotwin.twins.draw_twins`, :mod:`stereotwin.twins.scenario` and the segmenters.
Why each value was chosen is in the module that uses it and in docs/*.md.
"""

from __future__ import annotations

from types import MappingProxyType

__all__ = [
    "CALIBRATION_DEFAULTS", "FIT_DEFAULTS", "FIT_KAPPA_MULTIPLE", "FIT_MIN_BATCH_SIZE",
    "KAPPA_PUBLIC", "SCENARIO_MAX_LENGTH_NM", "SCENARIO_MAX_N_SCALE", "TWIN_SET_DEFAULTS",
    "VOXEL_SIZE_NM", "segmentation_defaults",
]

#: Defaults of :class:`stereotwin.hull.FitConfig` (every field but ``discriminator_channels``,
#: which belongs to :mod:`stereotwin.hull.networks`). The paper's (Sec. 2.3.4) where it
#: gives them; ``steps``, ``critic_batchnorm``, ``ema_decay``, ``num_threads``, the BatchNorm
#: recompute and the snapshot selection measured
#: (docs/hull.md).
FIT_DEFAULTS = MappingProxyType({
    "batch_size": 512,
    "lr_generator": 0.01,
    "lr_discriminator": 1e-4,
    "critic_every": 10,
    "critic_batches": 10,
    "critic_batch_size": 256,
    "kappa": 16,
    "use_discriminator": True,
    "steps": 6000,
    "seed": 0,
    "checkpoint_every": 250,
    "progress_every": 10,
    "device": "auto",
    "softmax_temperature": 1.0,
    "roughness_threshold_px": 2.0,
    "critic_batchnorm": "joint",
    "condon_shortley": False,
    "num_threads": 1,
    "ema_decay": 0.995,
    "bn_recompute_batches": 64,
    "select_snapshots": False,
    "holdout_fraction": 0.2,
    "select_every": 500,
    "select_n_model": 1000,
})

#: The generator's BatchNorm needs at least two hulls per batch.
FIT_MIN_BATCH_SIZE = 2
#: ``kappa`` must be a multiple of this: the discriminator pools twice by two.
FIT_KAPPA_MULTIPLE = 4

#: Voxel size of the packing calibration and of the twins (paper §3: the HR pixel size).
VOXEL_SIZE_NM = 0.102

#: Defaults of :func:`stereotwin.twins.calibrate_packing` that the service exposes.
CALIBRATION_DEFAULTS = MappingProxyType({
    "n_hulls": 4,
    "seed": 0,
    "voxel_size_nm": VOXEL_SIZE_NM,
})

#: Defaults of a twin set (:func:`stereotwin.pipeline.draw_twin_set`).
TWIN_SET_DEFAULTS = MappingProxyType({
    "count": 100,
    "seed": 0,
    "voxel_size_nm": VOXEL_SIZE_NM,
})

#: Scenario bounds (:class:`stereotwin.twins.Scenario`): ``n_scale`` in (0, max],
#: ``r_sphere_nm`` in (0, max] nm, ``delta_nm`` in [0, max] nm.
SCENARIO_MAX_N_SCALE = 10.0
SCENARIO_MAX_LENGTH_NM = 50.0

#: Angles of the radius functions the service publishes per particle (§3: 128).
KAPPA_PUBLIC = 128


def segmentation_defaults(kind: str) -> dict:
    """Keyword defaults of the segmenter of ``kind``, read from its signature.

    Parameters
    ----------
    kind : {'lowres', 'highres'}
        :func:`stereotwin.segmentation.segment_lowres` or
        :func:`~stereotwin.segmentation.segment_highres`.

    Returns
    -------
    dict
        Parameter name -> default, JSON-ready (tuples as lists); the image and its pixel
        size are not parameters.
    """
    import inspect

    from stereotwin import segmentation
    from stereotwin.jsonable import to_jsonable

    if kind not in ("lowres", "highres"):
        raise ValueError(f"kind must be 'lowres' or 'highres', got {kind!r}")
    fn = segmentation.segment_lowres if kind == "lowres" else segmentation.segment_highres
    out = {}
    for i, (name, p) in enumerate(inspect.signature(fn).parameters.items()):
        if i < 2 or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue  # the image and its pixel size come with the image
        out[name] = None if p.default is inspect.Parameter.empty else p.default
    return to_jsonable(out)
