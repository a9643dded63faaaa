"""The grammar of a viewpoint set's name (``upper-2``, ``full-1``): what the settings and requests accept.

A leaf module, so that ``config`` can check ``POSEBANK_VIEWS`` without importing the engine; the sets themselves
are made in ``engine.viewpoints``.
"""

from __future__ import annotations

from service.errors import InvalidInput

HEMISPHERES = ("upper", "full")
MAX_LEVEL = 4


def parse_views(spec: str) -> tuple[str, int]:
    """``"upper-2"`` → ``("upper", 2)``; raises InvalidInput naming the accepted forms."""
    try:
        hemisphere, level_text = spec.strip().split("-")
        level = int(level_text)
    except ValueError:
        raise InvalidInput(f"views must look like 'upper-2' or 'full-2', got {spec!r}") from None
    if hemisphere not in HEMISPHERES or not 0 <= level <= MAX_LEVEL:
        raise InvalidInput(
            f"views must be one of {HEMISPHERES} and a level 0..{MAX_LEVEL} (e.g. 'full-2'), got {spec!r}"
        )
    return hemisphere, level
