"""Warnings that name the user's line: the stack level of the first caller outside this package.

A filter warns from deep inside its construction or its ``reset`` (a wrapper over the core over the certificate),
and how deep depends on which adapter was called. :func:`user_stacklevel` counts the frames from the function that
warns up to the first one outside :mod:`wrappers` and :mod:`agents`, so that every warning points at the line that
built or reset the filter, whichever way it was reached.
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["user_stacklevel", "warn_once"]

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_PACKAGES = tuple(os.path.join(_ROOT, name) + os.sep for name in ("wrappers", "agents"))


def user_stacklevel() -> int:
    """The ``stacklevel`` for :func:`warnings.warn`, called in the function that calls this one, that names the
    first frame outside the package (1 when that function is itself outside it)."""
    frame = sys._getframe(1)  # the function that warns
    level = 1
    while frame.f_back is not None and os.path.abspath(frame.f_code.co_filename).startswith(_PACKAGES):
        frame = frame.f_back
        level += 1
    return level


def warn_once(holder, flag: str, message: str, category: type[Warning]) -> None:
    """Warn with ``message`` (naming the user's line) unless ``holder``'s attribute ``flag`` says it was shown
    already; then set it: the filters' once-per-object warnings."""
    if not getattr(holder, flag, False):
        warnings.warn(message, category, stacklevel=user_stacklevel())
        setattr(holder, flag, True)
