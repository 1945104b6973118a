"""StereoTwin science layer: stereological 3D modelling of nanoparticles from TEM.

Implements Fuchs et al., *Stereological 3D modeling of nano-scale catalyst
particles using TEM projections*: image intake, segmentation, radial
representation and 2D descriptors, the high-resolution outline analysis,
a synthetic TEM generator, the spherical-harmonics hull model fitted by a GAN,
and the sphere packing model with its digital twins.

This package imports no web or database code. Submodules are loaded lazily so
that ``import stereotwin`` (and the image intake the API needs) never loads
torch; only the hull-model modules do.
"""

import importlib

__version__ = "0.1.0"

_SUBMODULES = {
    "errors",
    "intake",
    "jsonable",
    "segmentation",
    "radial",
    "descriptors2d",
    "outline",
    "synthetic",
    "hull",
    "twins",
}


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _SUBMODULES)
