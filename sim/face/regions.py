"""Material labels of the sim face's vertices: the renderer's albedo and specular classes.

The numbers are the renderer's albedo slots; the names are what the renderer keys its
specular weights on. They are the simulator's own (``fitting`` has a painted-region enum of
its own; the two never meet).
"""

from __future__ import annotations

import enum


class Region(enum.IntEnum):
    """What a vertex is made of."""

    SKIN = 0
    LIPS = 1
    SCLERA = 2
    IRIS = 3
    PUPIL = 4
    BROW = 5
    MOUTH_INTERIOR = 6
    TEETH = 7
    TONGUE = 8
    NOSTRIL = 9
    EYELID_LINE = 10
    GUM = 11
    FRAME = 12  # glasses
    BEARD = 13
