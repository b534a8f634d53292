"""Warnings attributed to the user's line (floor 1, standard library only).

``warnings.warn(..., stacklevel=k)`` names the frame ``k`` levels up, which inside a package of many
layers (and under ``jax.jit``, whose tracing adds frames of its own) is one of our lines or JAX's:
the user reads ``vrr_jax/inverse.py:1056``. :func:`warn` walks up to the first frame outside
vrr_jax and the libraries it calls through (JAX, equinox, optimistix, lineax, contextlib), so the
warning names the user's call — their script's line or their notebook cell.
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["warn"]

_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep
_THROUGH = tuple(f"{os.sep}{name}{os.sep}" for name in ("jax", "jaxlib", "equinox", "optimistix", "lineax",
                                                         "jaxtyping", "tqdm"))
_STDLIB_THROUGH = ("contextlib.py", "functools.py")


def _internal(filename: str) -> bool:
    return (filename.startswith(_PACKAGE) or any(part in filename for part in _THROUGH)
            or filename.endswith(_STDLIB_THROUGH) or filename.startswith("<frozen"))


def warn(message: str, category: type[Warning] = UserWarning) -> None:
    """``warnings.warn(message, category)`` attributed to the first caller outside the package."""
    frame, level = sys._getframe(1), 1
    while frame is not None and _internal(frame.f_code.co_filename):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level + 1 if frame is not None else 2)
