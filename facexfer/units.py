"""The unit a face mesh is in, found from its eye width or given, for files whose unit is fixed (glTF: metres)."""

from __future__ import annotations

import math

from ._checks import is_positive

__all__ = ["UNITS", "EYE_WIDTH_M", "resolve_unit", "check_unit"]

#: Metres per unit of each unit a head is commonly modelled or scanned in.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}

#: The eye width (outer to inner corner of one eye, facexfer's unit of length) of an adult, in metres: the
#: ICT generic's is 2.69 cm; the NIOSH headforms' 3.0-3.2 cm.
EYE_WIDTH_M = 0.029

#: A head whose eye width, read in its best unit, is more than this factor off :data:`EYE_WIDTH_M` has no
#: unit that can be trusted (a stylised head, a toy, a statue): it is written unscaled and said so.
UNIT_TOLERANCE = 2.0


def check_unit(unit) -> None:
    """FacexferError unless ``unit`` is ``"auto"`` or one of :data:`UNITS`."""
    from .errors import FacexferError

    if unit != "auto" and (not isinstance(unit, str) or unit not in UNITS):
        raise FacexferError(f"unknown unit {unit!r}; expected auto or one of {', '.join(UNITS)}")


def resolve_unit(unit: str, w_eye: float) -> tuple[str | None, float, str]:
    """The unit, the metres per unit, and a sentence saying how it was chosen.

    Parameters
    ----------
    unit : str
        ``"auto"``: the unit in which the mesh's eye width ``w_eye`` is closest to an adult's (within a
        factor of :data:`UNIT_TOLERANCE`; else None, scale 1); or one of :data:`UNITS`.
    w_eye : float
        The fitted eye width, in the mesh's units.
    """
    check_unit(unit)
    if not is_positive(w_eye):
        raise ValueError(f"w_eye must be a finite number above 0 (the fitted eye width, in the mesh's units); got "
                         f"{w_eye!r}")
    if unit != "auto":
        return unit, UNITS[unit], f"{unit}, as given"
    best = min(UNITS, key=lambda u: abs(math.log(w_eye * UNITS[u] / EYE_WIDTH_M)))
    off = w_eye * UNITS[best] / EYE_WIDTH_M
    if not 1 / UNIT_TOLERANCE <= off <= UNIT_TOLERANCE:
        return None, 1.0, (f"unknown: its eye width is {w_eye:.4g} units, a human's in no unit ({', '.join(UNITS)}); "
                           f"written unscaled (give the unit: --unit)")
    return best, UNITS[best], f"{best}, from its eye width ({w_eye:.3g} {best})"
