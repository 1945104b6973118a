"""Typed errors of the science layer.

Every rejection of user input raises a subclass of :class:`StereoTwinError`
with a message a person can act on. ``code`` is a stable machine-readable
identifier (the service maps it to an HTTP status and a problem type).
"""


class StereoTwinError(Exception):
    """Base class of all errors raised on purpose by StereoTwin."""

    code = "stereotwin_error"


class ParameterError(StereoTwinError, ValueError):
    """A parameter is outside its valid range or of the wrong kind."""

    code = "invalid_parameter"


class ImageError(StereoTwinError, ValueError):
    """An image file or array cannot be used."""

    code = "invalid_image"


class EmptyFileError(ImageError):
    """The file has no bytes."""

    code = "empty_file"


class NotAnImageError(ImageError):
    """The bytes are not an image in any supported format."""

    code = "not_an_image"


class UnsupportedFormatError(ImageError):
    """The file is an image, but of a kind StereoTwin cannot read (e.g. RGB stacks)."""

    code = "unsupported_format"


class TruncatedImageError(ImageError):
    """The file ends before all the pixels it declares."""

    code = "truncated_image"


class ImageTooLargeError(ImageError):
    """The declared dimensions exceed the configured pixel limit."""

    code = "image_too_large"


class ImageTooSmallError(ImageError):
    """The image is too small to hold a particle (e.g. 1 x 1)."""

    code = "image_too_small"


class NonFiniteImageError(ImageError):
    """Some pixels are NaN or infinite."""

    code = "non_finite_pixels"


class ConstantImageError(ImageError):
    """All pixels have the same value: nothing to segment."""

    code = "constant_image"


class MissingPixelSizeError(ImageError):
    """Neither the file's metadata nor the caller gives a pixel size."""

    code = "missing_pixel_size"


class CorruptImageError(ImageError):
    """The file starts like a supported format but its structure cannot be decoded."""

    code = "corrupt_image"
