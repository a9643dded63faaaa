"""Shape checks that open engine functions, so a wrong array fails with a message, not deep inside numpy."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.errors import InvalidInput


class ShapeError(InvalidInput):
    code = "bad_shape"


def check_shape(array: np.ndarray, shape: Sequence[int | str], name: str = "array") -> None:
    """Raise ShapeError unless ``array`` has ``shape``; string entries are free symbols.

    Example: ``check_shape(R, ("N", 3, 3), "R_m2c")``.
    """
    actual = np.shape(array)
    if len(actual) != len(shape) or any(
        isinstance(want, int) and want != got for want, got in zip(shape, actual)
    ):
        wanted = "(" + ", ".join(str(s) for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {wanted}, got {tuple(actual)}")
