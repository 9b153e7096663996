"""Expression names as users' tools expect them: ARKit's, Live Link Face's, or the generic's own.

The ICT model names its shapes ARKit-style with ``_L``/``_R`` for the face's own left and right
(``eyeBlink_L`` moves the lids on the face's +x side, which is the face's left: checked on the model in
``tests/test_names.py``), as ARKit's ``eyeBlinkLeft`` does. ARKit has one ``browInnerUp`` and one
``cheekPuff`` where the ICT model has a left and a right half: those are written as the sum of the halves'
displacements, and the halves are kept under the generic's names (they are not ARKit shapes). ARKit's
``tongueOut`` has no ICT shape: it is reported missing, never made up.
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["ARKIT", "SCHEMES", "rename", "check_scheme", "arkit_name", "Shapes"]

#: Apple's 52 ARKit blend shape locations, in the order Apple lists them.
ARKIT = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft", "mouthPressRight",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight", "browDownLeft",
    "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)

#: The naming schemes: the generic's own, ARKit's camelCase, Live Link Face's PascalCase.
SCHEMES = ("ict", "arkit", "livelink")


def arkit_name(name: str) -> str | None:
    """The ARKit name of a generic's shape named ICT-style (``eyeBlink_L`` -> ``eyeBlinkLeft``), or None."""
    for suffix, side in (("_L", "Left"), ("_R", "Right")):
        if name.endswith(suffix):
            name = name[: -len(suffix)] + side
            break
    return name if name in ARKIT else None


def _spelled(arkit: str, scheme: str) -> str:
    return arkit[0].upper() + arkit[1:] if scheme == "livelink" else arkit


class Shapes(Mapping):
    """Written name -> displacement, each made when it is asked for from the generic's shapes it is made of
    (one, or the halves summed): a result of many expressions on a large mesh is not held twice."""

    def __init__(self, source, names: dict):
        self.source, self.names = source, names

    def __getitem__(self, key):
        parts = self.names[key]
        return self.source[parts[0]] if len(parts) == 1 else sum(self.source[p] for p in parts)

    def __iter__(self):
        return iter(self.names)

    def __len__(self):
        return len(self.names)


def check_scheme(scheme) -> None:
    """FacexferError unless ``scheme`` is one of :data:`SCHEMES`."""
    from .errors import FacexferError

    if not isinstance(scheme, str) or scheme not in SCHEMES:
        raise FacexferError(f"unknown expression naming {scheme!r}; expected one of {', '.join(SCHEMES)}")


def rename(displacements, scheme: str = "ict", generic_names=None, lazy: bool = False) -> tuple[dict, dict]:
    """The shapes under ``scheme``'s names, and a manifest of what was done.

    Parameters
    ----------
    displacements : dict of str -> (n, 3) ndarray
        Each shape's displacement, under the generic's names.
    scheme : {"ict", "arkit", "livelink"}
        ``ict``: the generic's names, as they are. ``arkit``: Apple's camelCase (``eyeBlinkLeft``).
        ``livelink``: the same in PascalCase, as Live Link Face writes them (``EyeBlinkLeft``).
    generic_names : list of str, optional
        All the generic's shapes, when ``displacements`` holds some of them: ``missing`` then names what the
        generic cannot make, not what was not asked for (default: the keys of ``displacements``).
    lazy : bool
        Return the shapes as :class:`Shapes`, each made from ``displacements`` (any mapping) when asked for.

    Returns
    -------
    shapes : dict of str -> (n, 3) ndarray
        ARKit's shapes first, in Apple's order, then the shapes that have no ARKit name under the generic's.
    manifest : dict
        ``scheme``; ``names``: each written name -> the generic's shapes it is made of (one, or the halves
        summed); ``not_arkit``: the generic's shapes with no ARKit name (kept under their own);
        ``missing``: ARKit shapes the generic cannot make (empty for ``ict``).
    """
    check_scheme(scheme)
    if scheme == "ict":
        plan = {k: [k] for k in displacements}
        shapes = Shapes(displacements, plan) if lazy else dict(displacements)
        return shapes, {"scheme": "ict", "names": plan, "not_arkit": [], "missing": []}
    import numpy as np

    sources = _sources(list(displacements))  # a second shape of one ARKit name is not used for it
    used = {name for names in sources.values() if len(names) == 1 for name in names}
    shapes, names = {}, {}
    for a in ARKIT:
        if a in sources:
            written = _spelled(a, scheme)
            parts = sources[a]
            if not lazy:
                shapes[written] = (displacements[parts[0]] if len(parts) == 1 else
                                   np.sum([displacements[p] for p in parts], axis=0))
            names[written] = list(parts)
    not_arkit = [n for n in displacements if n not in used]
    for n in not_arkit:
        written = n if n not in names else f"{n}_generic"  # a second shape of an ARKit name: not hidden by it
        if not lazy:
            shapes[written] = displacements[n]
        names[written] = [n]
    makeable = set(sources) if generic_names is None else set(_sources(list(generic_names)))
    return (Shapes(displacements, names) if lazy else shapes), {"scheme": scheme, "names": names, "not_arkit": not_arkit,
                    "missing": [_spelled(a, scheme) for a in ARKIT if a not in makeable]}


def _sources(names: list) -> dict:
    """ARKit name -> the generic's shapes it is made of, for a generic with shapes ``names``."""
    sources = {}
    for name in names:
        a = arkit_name(name)
        if a is not None and a not in sources:
            sources[a] = [name]
    for a in ARKIT:  # a shape ARKit has once that the generic has in halves: their sum
        if a not in sources and f"{a}_L" in names and f"{a}_R" in names:
            sources[a] = [f"{a}_L", f"{a}_R"]
    return sources
