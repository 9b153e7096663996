"""The whole job, in the paper's four steps: landmarks, deformable fit, deformation transfer, interpolation.

    result = facexfer.transfer(generic, target)
    result.expressions["jawOpen"]        # (n_target, 3), the individual's own vertex order
    result.save("out/")                   # OBJ per expression, neutral, landmarks.json, expressions.glb
"""

from __future__ import annotations

from collections.abc import Mapping

import json
import os
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from ._files import as_path, atomic_folder
from .deform import (MAX_UNEVEN_STRETCH, Correspondence, FitResult, bare_eyes, correspond, fit, missing_openings,
                     release_landmarks, uneven_stretch)
from ._checks import counted
from .errors import FacexferError, MeshError
from .generic import GenericModel, check_expression_name
from .geometry import fit_similarity
from .interpolate import coverage_weights, interpolate_displacements
from .io import MESH_FORMATS, not_carried, read_mesh, write_meshes
from .landmarks import LandmarkError, Landmarks, detect_landmarks, patches
from .mesh import NOISY, NOISY_RINGS, Mesh, fitting_surface
from .parts import jaw_motion, jaw_region, moves_jaw, separate_parts
from .progress import as_progress
from .transfer import DeformationTransfer, generic_anchors, generic_contacts, transfer_generic_expressions

__all__ = ["transfer", "TransferResult", "precompute"]

#: Displacements are kept in full within FALLOFF[0] w_eye of the fitted generic and fade out by FALLOFF[1].
FALLOFF = (0.1, 0.5)
#: Expressions carried to the target this many at a time (one sparse product each): the target's displacements
#: of all 53 are not held beside its expressions (820 MB each on a 1M-face scan).
INTERPOLATE_AT_ONCE = 8


def _moved(mesh: Mesh, shapes, name: str) -> Mesh:
    """``mesh`` displaced by ``shapes[name]`` (made when asked for: :func:`facexfer.io.write_meshes`)."""
    return mesh.with_vertices(mesh.V + shapes[name])


@dataclass
class TransferResult:
    """Everything the pipeline produced for one individual.

    Attributes
    ----------
    target : Mesh
        The individual's neutral, as given.
    landmarks, landmarks_first_pass : Landmarks
        Final landmarks (after the refinement pass, if run) and those of the first pass.
    deformed : Mesh
        The fitted generic (generic vertex order, target shape and frame).
    fit : FitResult
        With every annealing step (for the viewer and notebooks).
    correspondence : Correspondence
        Each target vertex on the fitted generic.
    expressions : dict of str -> (n_target, 3) ndarray
        The individual's expressions, absolute positions in the target's vertex order.
    timings : dict of str -> float
        Seconds per stage.
    missing_openings : list of str
        The generic's openings (eyes, mouth) that the target is closed at, each named by the generic
        landmark nearest it (:func:`facexfer.deform.missing_openings`): expressions that open them
        stretch the target's surface across, and those that close them further fold it (a blink on a shut
        eye: the upper lid's skin moves down over the scan's own lid, which the generic's eyeball was).
    generic_expressions : dict of str -> (n_generic, 3) ndarray
        Each expression's displacement on the fitted generic (its vertex order, the target's frame and
        unit), as stage 3 gave it and before stage 4 carried it to the target.
    generic : GenericModel
        The generic the result came from.
    tolerated : list of str
        What the target carried that the stages fitted around (:func:`facexfer.mesh.fitting_surface`):
        vertices repeated at seams, faces without area or repeated, faces wound against their neighbours,
        non-manifold edges, separate parts beside the skin; each said for a user. The outputs keep every
        vertex and face as given.
    parts : list of facexfer.parts.Part
        The target's separate parts that are not skin (eyeballs, teeth, debris: :mod:`facexfer.parts`), left
        out of the fit, their vertices in the target's order, and how each moves.
    uneven_stretch : float or None
        How unevenly the fit stretched the generic's face (:func:`facexfer.deform.uneven_stretch`, on the skin
        it was fitted to): above :data:`facexfer.deform.MAX_UNEVEN_STRETCH`, detected landmarks are flagged.
    """

    target: Mesh
    landmarks: Landmarks
    landmarks_first_pass: Landmarks
    deformed: Mesh
    fit: FitResult
    correspondence: Correspondence
    expressions: dict
    timings: dict = field(default_factory=dict)
    generic_expressions: dict = field(default_factory=dict, repr=False)
    generic: GenericModel | None = field(default=None, repr=False)
    missing_openings: list = field(default_factory=list)
    tolerated: list = field(default_factory=list)
    parts: list = field(default_factory=list)
    uneven_stretch: float | None = None

    def __repr__(self) -> str:  # a notebook shows this: what the result is, not its arrays (24k characters)
        said = [counted(len(self.expressions), "expression"),
                "landmarks " + ("low confidence" if self.landmarks.low_confidence else "confident")]
        if self.tolerated:
            said.append(f"{len(self.tolerated)} tolerated")
        if self.missing_openings:
            said.append(f"closed openings: {', '.join(self.missing_openings)}")
        return f"TransferResult({self.target!r}, {', '.join(said)})"

    def save(self, folder: str | os.PathLike, format: str = "obj", progress=False, names: str = "ict",
             unit: str = "auto", sparse: bool = False, topology: str = "target") -> Path:
        """Write the individual's expressions to ``folder`` (replaced atomically as a whole: it must be new,
        empty, or hold only what facexfer wrote there, else :class:`facexfer.OutputError` and nothing is
        touched).

        Writes ``neutral.FMT`` and ``EXPRESSION.FMT`` for each expression (``format``: obj, ply, stl, off, or
        glb for the glTF alone), ``expressions.glb`` (the neutral with one morph target per expression),
        ``names.json`` (each written name and the generic's shapes it is made of), ``landmarks.json``, and
        ``result.npz`` (fit steps, correspondence, fitted generic, and the generic's neutral, landmarks,
        patches and expression displacements: what ``facexfer view`` and ``facexfer render`` show).

        In the target's topology (``topology="target"``), the meshes have the target's vertices in its
        order. A target read from a file keeps what the file carried: an OBJ output is the target's file
        with new ``v`` lines (its texture coordinates, normals, materials, every other line as they were),
        and the materials and textures it names are copied beside it; the glTF carries its texture
        coordinates, normals, colours and textures. In the generic's topology (``"generic"``), they are the
        fitted generic and its expressions: the generic's vertices, faces and texture coordinates
        (:attr:`GenericModel.uv`) exactly, so every individual fitted with one generic shares one vertex
        order (a registered mesh), with the generic's openings (an open mouth where a scan is closed).
        ``"both"``: the target's in ``folder``, the generic's in ``folder/generic``.

        Parameters
        ----------
        folder : str or path-like
        format : {"obj", "ply", "stl", "off", "glb"}
        progress : bool or Progress
            A line with the writing's time, and what was chosen (unit, names).
        names : {"ict", "arkit", "livelink"}
            The expressions' names (:func:`facexfer.names.rename`): the generic's, Apple's ARKit
            camelCase, or Live Link Face's PascalCase.
        unit : str
            The target's unit, for the glTF, which is in metres: ``"auto"`` (from the fitted eye width,
            :func:`facexfer.units.resolve_unit`) or one of ``m``, ``cm``, ``mm``, ``in``.
        sparse : bool
            The glTF's morph targets as sparse accessors: only the vertices that move by more than
            :data:`SPARSE_TOLERANCE` w_eye (or whose normal turns).
        topology : {"target", "generic", "both"}
            Whose vertices and faces the meshes have (above).
        """
        import warnings

        from .names import rename
        from .units import resolve_unit

        fmt = check_save_options(format, names, unit, topology)
        generic_names = self.generic.expression_names if self.generic is not None else None
        if topology != "target" and (self.generic is None or any(n not in self.generic_expressions
                                                                 for n in self.expressions)):
            raise FacexferError(f"topology {topology!r} needs the fitted generic's expressions and the generic, which "
                                f"this result does not hold (a result read back from a folder); run the transfer "
                                f"again to write them")
        # each displacement made when it is written, not all at once: a large scan's 53 are gigabytes
        shapes, manifest = rename(_Differences(self.expressions, self.target.V), names, generic_names, lazy=True)
        for name in shapes:  # each becomes a file name in the folder
            check_expression_name(name)
        unit_name, scale, unit_said = resolve_unit(unit, self.fit.w_eye)
        extras = {"unit": unit_name, "metres_per_unit": scale, "unit_chosen": unit_said, "names": manifest["scheme"]}
        folder = as_path(folder, "the output folder")
        prog = as_progress(progress)
        where = {"target": [("target", "")], "generic": [("generic", "")],
                 "both": [("target", ""), ("generic", "generic/")]}[topology]
        files = ("" if fmt == "glb" else f"{len(shapes) + 1} {fmt.upper()} files, ") + "expressions.glb"
        said = " and ".join(f"{prefix or 'the folder'} ({kind}'s topology)" for kind, prefix in where)
        notes = []
        with prog.stage(f"writing {files}" + (f" to {said}" if topology != "target" else "")), \
                atomic_folder(folder) as tmp:
            own, baked, complete = None, {}, None
            for kind, prefix in where:
                out = tmp / prefix
                out.mkdir(exist_ok=True)
                if kind == "target":
                    own = self._write_target(out, fmt, shapes, {**extras, "topology": kind}, unit_name, scale, sparse,
                                             notes)
                else:
                    baked, complete = self._write_generic(out, fmt, lambda D: rename(D, names, generic_names,
                                                                             lazy=True)[0],
                                                          {**extras, "topology": kind}, scale, sparse, notes, prog)
            (tmp / "names.json").write_text(json.dumps(manifest, indent=1))
            R = self.landmarks.alignment.R
            info = {"landmarks": self.landmarks.as_dict(), "landmarks_first_pass": self.landmarks_first_pass.as_dict(),
                    "timings": self.timings, "expressions": list(self.expressions), "w_eye": self.fit.w_eye,
                    "w_eye_generic": self.generic.w_eye, "view": (R @ self.generic.axes[:, 2]).tolist(),
                    "up": (R @ self.generic.axes[:, 1]).tolist(), "unit": unit_name, "topology": topology,
                    **({"texture": baked} if baked else {})}
            (tmp / "landmarks.json").write_text(json.dumps(info, indent=1))
            self._save_arrays(tmp / "result.npz", complete)
        prog.say(f"glTF in metres; the target's unit: {unit_said}" if own is None else
                 f"glTF: the target's own, with {len(shapes)} morph targets more, in its own units")
        if manifest["scheme"] != "ict":
            prog.say(naming_summary(manifest))
        if self.target.appearance is not None and topology != "generic":
            notes += list(self.target.appearance.notes)  # what the target's file had that is not kept
        for note in notes:  # said where the user looks: the progress lines, else a warning
            if progress:
                prog.say(f"note: {note}")
            else:
                warnings.warn(f"{folder}: {note}", stacklevel=2)
        return folder

    def _write_target(self, out: Path, fmt: str, shapes, extras: dict, unit_name, scale, sparse, notes):
        """The target-topology files in ``out``; returns the target's own glTF template, if it has one."""
        from .gltf import GltfTemplate, SharedMeshMoves, _not_carried, _texture_transforms, write_glb

        V = self.target.V
        if fmt != "glb":
            # each expression's mesh made as its file is written: a large scan's 53 are gigabytes
            write_meshes([(self.target, out / f"neutral.{fmt}")] +
                         [(partial(_moved, self.target, shapes, name), out / f"{name}.{fmt}") for name in shapes])
            notes += self._write_materials(out, fmt) + not_carried(self.target, fmt)
        tolerance = SPARSE_TOLERANCE * self.fit.w_eye if sparse else None
        own = self.target.template if isinstance(self.target.template, GltfTemplate) else None
        if own is not None:  # the target's own glTF, its skin and morph targets kept, gains the expressions
            try:
                data = own.glb(V, self.target.F, shapes, sparse=tolerance)
            except SharedMeshMoves as exc:  # its file cannot carry them: facexfer's own glTF, and why
                name = own.name or "its file"
                notes += [f"expressions.glb is facexfer's own glTF of the mesh, not {name} with the expressions "
                          f"added: {exc}"] + _not_carried(own.doc, Path(name))
                if _texture_transforms(own.doc):
                    notes.append(f"{name}: its texture transforms (KHR_texture_transform) are not carried into "
                                 f"facexfer's glTF either")
                own = None
        if own is not None:
            for name in ("expressions.glb",) + (("expressions.vrm",) if own.is_vrm else ()):
                (out / name).write_bytes(data)
            if unit_name not in (None, "m"):  # glTF is in metres; this file is not, by its eye width
                notes.append(f"its coordinates look like {unit_name} (its eye width is {self.fit.w_eye:.3g} "
                             f"units) though glTF's unit is the metre: importers show it {1 / scale:g} times too "
                             f"large; its own units are kept, since its nodes and skin are in them")
        else:
            upright, said = _upright(self.landmarks.alignment.R, self.generic.axes)
            if said:
                notes.append(said)
            write_glb(out / "expressions.glb", V, self.target.F, shapes, name=_object_name(self.target),
                      appearance=self.target.appearance, scale=scale, sparse=tolerance, extras={"facexfer": extras},
                      notes=notes, upright=upright)
        return own

    def _write_generic(self, out: Path, fmt: str, renamed, extras: dict, scale, sparse, notes, prog):
        """The generic-topology files in ``out``: the fitted generic with its interior placed for the individual
        (:mod:`facexfer.interior`, where the generic has one), its expressions, the generic's texture
        coordinates, and the target's colour baked onto them (:meth:`_bake`) when the target has one. Returns
        what the bake found, for ``landmarks.json``, and the complete head (V, F, displacements (E, N, 3) in
        the result's expression order) for ``result.npz`` where the generic has an interior (else None)."""
        from .appearance import Appearance
        from .bake import has_colour
        from .gltf import write_glb
        from .interior import complete_layout, place_interior, still_parts
        from .obj import material_files

        V, F, uv = self.deformed.V, self.deformed.F, self.generic.uv
        shapes = {n: self.generic_expressions[n] for n in self.expressions}
        inner = self.generic.interior
        if inner is not None:  # the complete head: the interior placed for the individual, its faces after the skin's
            placed = place_interior(self.generic, V, self.fit.alignment, shapes, self.fit.w_eye)
            V, (F, uv) = np.vstack([V, placed.V]), complete_layout(self.generic)
            shapes = _Joined(shapes, placed.expressions)
            parts = ", ".join(f"{n} ({'rigid' if r else 'soft'})" for n, r in zip(inner.names, inner.rigid))
            prog.say(f"the generic's interior placed for the individual: {parts}")
            moved = {k: v for k, v in placed.moved_back.items() if v > 0}
            if moved:
                prog.say("moved back to clear the fitted lids: " + ", ".join(f"{k} {v:.3f} w_eye"
                                                                           for k, v in moved.items()))
            looks = [n for n in self.expressions if n.startswith("eyeLook")]
            unturned = {k: v for k, v in still_parts(self.generic, looks).items() if k.startswith("eye") and v}
            if unturned:  # a user expects the eyes to turn there
                prog.say(f"the generic's own {', '.join(sorted(set(sum(unturned.values(), []))))} do not turn its "
                         f"{' and '.join(unturned)}: neither do the individual's")
        complete = None if inner is None else (V, F, np.stack([shapes[n] for n in self.expressions]).astype(np.float32)
                                               if self.expressions else np.zeros((0,) + V.shape, dtype=np.float32))
        shapes = renamed(shapes)
        look, baked, images = None, {}, {}
        if uv is not None:
            look = Appearance(uv=uv[0], corner_uv=uv[1])
            if has_colour(self.target):
                look, baked, images = self._bake(out, Mesh(V, F, tolerant=True), uv, notes, prog)
        mesh = Mesh(V, F, appearance=look, tolerant=True)
        if fmt != "glb":
            write_meshes([(mesh, out / f"neutral.{fmt}")] +
                         [(partial(_moved, mesh, shapes, name), out / f"{name}.{fmt}") for name in shapes])
            if fmt == "obj":
                for rel, data in material_files(look, images=images).items():
                    (out / rel).write_bytes(data)
            notes += [f"{note} (the generic's topology)" for note in not_carried(mesh, fmt)]
        write_glb(out / "expressions.glb", mesh.V, mesh.F, shapes, appearance=mesh.appearance, scale=scale,
                  sparse=SPARSE_TOLERANCE * self.fit.w_eye if sparse else None,
                  extras={"facexfer": extras}, notes=notes)
        return baked, complete

    def _bake(self, out: Path, head: Mesh, uv, notes, prog):
        """The target's colour baked onto the skin's UV tiles (``texture.png`` for a layout of one tile, else
        ``texture_<UDIM>.png`` each, and ``texture_covered*.png``); returns the appearance with a material per
        tile (the interior's faces one of their own, untextured), what was found, and each material's image
        file."""
        from .appearance import Appearance, Material
        from .bake import bake_texture, udim, uv_tiles

        n_skin = self.deformed.n_faces
        tiles = uv_tiles(*uv)
        skin_tiles = sorted({tuple(t) for t in tiles[:n_skin]})
        materials, images, covered, texels = [], {}, 0, 0
        face_material = np.full(len(head.F), len(skin_tiles), dtype=np.int64)  # the interior's
        for k, tile in enumerate(skin_tiles):
            faces = np.flatnonzero((tiles[:n_skin] == tile).all(axis=1))
            bake = bake_texture(head, uv[0], uv[1], self.target, self.fit.w_eye, notes=notes, faces=faces,
                                tile=tile)
            stem = "texture" if len(skin_tiles) == 1 else f"texture_{udim(tile)}"
            png = bake.png()
            (out / f"{stem}.png").write_bytes(png)
            (out / f"{stem.replace('texture', 'texture_covered')}.png").write_bytes(bake.covered_png())
            name = "skin" if len(skin_tiles) == 1 else f"skin_{udim(tile)}"
            materials.append(Material(name, image=png))
            images[name] = f"{stem}.png"
            face_material[faces] = k
            covered, texels = covered + int(bake.covered.sum()), texels + int(bake.inside.sum())
        if len(head.F) > n_skin:
            materials.append(Material("interior", color=(0.8, 0.75, 0.7)))
        share = covered / max(texels, 1)
        prog.say(f"texture baked onto the generic's UVs ({', '.join(images.values())}): {share:.0%} of the skin's "
                 f"texels from the target, the rest filled from their neighbours (texture_covered*.png)")
        look = Appearance(uv=uv[0], corner_uv=uv[1], materials=tuple(materials), face_material=face_material)
        return look, {"size": int(bake.image.shape[0]), "covered_share": share, "images": list(images.values())}, \
            images

    def _write_materials(self, folder: Path, fmt: str) -> list:
        """The files the mesh outputs in ``folder`` refer to: an OBJ's own MTL and images, a PLY's texture
        (copied), or the MTL and images facexfer writes for OBJs of a mesh not read from an OBJ; returns what
        could not be copied."""
        from ._files import copy_beside
        from .obj import ObjTemplate, material_files

        look = self.target.appearance
        if look is None:
            return []
        if fmt == "obj" and not isinstance(self.target.template, ObjTemplate):
            for rel, data in material_files(look).items():
                (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                (folder / rel).write_bytes(data)
            return []
        if fmt == "ply":  # a PLY names one image (MeshLab's TextureFile), not an MTL: that image alone
            from .io import _ply_texture

            named = _ply_texture(self.target)
            return copy_beside([f for f in look.files if Path(f[1]).as_posix() == named], folder) if named else []
        return copy_beside(look.files, folder) if look.files and fmt == "obj" else []

    def _save_arrays(self, path: Path, complete=None) -> None:
        import zipfile

        g = self.generic
        flat = patches(g)
        np.savez(path, target_V=self.target.V, target_F=self.target.F,
                 generic_V=g.neutral.V, generic_landmarks=g.landmark_positions(),
                 generic_displacements=np.stack([g.expressions[n] - g.neutral.V for n in self.expressions]
                                                ).astype(np.float32) if self.expressions else np.zeros((0, 0, 3)),
                 patch_indices=np.concatenate(flat), patch_offsets=np.cumsum([0] + [len(p) for p in flat]),
                 deformed_V=self.deformed.V, generic_F=self.deformed.F,
                 steps_V=np.stack([s["V"] for s in self.fit.steps]),
                 corr_faces=self.correspondence.faces, corr_bary=self.correspondence.bary,
                 corr_covered=self.correspondence.covered,
                 landmarks=self.landmarks.positions, landmarks_first_pass=self.landmarks_first_pass.positions,
                 expression_names=np.array(list(self.expressions), dtype=np.str_),
                 **({} if self.expressions else {"displacements": np.zeros((0, 0, 3), dtype=np.float32)}),
                 # the complete head of a generic-topology result, for the viewer and the renders
                 **({} if complete is None else {"complete_V": complete[0], "complete_F": complete[1],
                                                 "complete_n_skin": np.array(self.deformed.n_faces),
                                                 "complete_part": g.interior.part,
                                                 "complete_part_names": np.array(g.interior.names, dtype=np.str_),
                                                 "complete_displacements": complete[2]}))
        if self.expressions:
            # (E, n, 3) written an expression at a time, not stacked in memory first; float32 displacements, what
            # the viewer and the renders show, at half the size of float64 positions (26 MB of a 20k head's 42)
            shape = (len(self.expressions), *self.target.V.shape)
            with zipfile.ZipFile(path, "a") as zf, zf.open("displacements.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array_header_1_0(fh, {"descr": np.dtype("<f4").str, "fortran_order": False,
                                                          "shape": shape})
                for X in self.expressions.values():
                    fh.write((X - self.target.V).astype("<f4").tobytes())


class _Joined(Mapping):
    """Name -> the skin's displacement (a mapping of them) with the interior's stacked after it."""

    def __init__(self, skin, interior: dict):
        self.skin, self.interior = skin, interior

    def __getitem__(self, name):
        return np.vstack([self.skin[name], self.interior[name]])

    def __iter__(self):
        return iter(self.skin)

    def __len__(self):
        return len(self.skin)


class _Differences(Mapping):
    """Expression name -> its displacement from ``V``, made when asked for."""

    def __init__(self, expressions: dict, V: np.ndarray):
        self.expressions, self.V = expressions, V

    def __getitem__(self, name):
        return self.expressions[name] - self.V

    def __iter__(self):
        return iter(self.expressions)

    def __len__(self):
        return len(self.expressions)


#: ``save(topology=...)``: whose vertices and faces the meshes have.
TOPOLOGIES = ("target", "generic", "both")
#: ``save(sparse=True)``: displacements below this (in w_eye: 0.03 mm on an adult's head, finer than scanners
#: resolve) are left out.
SPARSE_TOLERANCE = 1e-3


def naming_summary(manifest: dict) -> str:
    """One sentence on a :func:`facexfer.names.rename` manifest: how many ARKit shapes, what is missing, what
    is not ARKit's."""
    from .names import ARKIT

    made = len(manifest["names"]) - len(manifest["not_arkit"])  # the ARKit shapes written (those asked for)
    combined = [f"{k} = {' + '.join(v)}" for k, v in manifest["names"].items() if len(v) > 1]
    parts = [f"names: {manifest['scheme']}, {made} of ARKit's {len(ARKIT)} shapes"]
    if manifest["missing"]:
        parts.append(f"the generic has no {', '.join(manifest['missing'])}")
    if combined:
        parts.append(f"summed from halves: {'; '.join(combined)}")
    if manifest["not_arkit"]:
        parts.append(f"not ARKit shapes, kept under the generic's names: {', '.join(manifest['not_arkit'])}")
    return "; ".join(parts)


def precompute(generic: GenericModel) -> bool:
    """Store in ``generic.cache`` what every transfer with it needs and nothing about a target decides.

    The landmark patches (exact geodesics), the coarse generic of the fit's early steps and of the
    landmark stage's template fit, the transfer's static anchors and its contact pairs. They are saved
    with the model, so a loaded model does not compute them again. Returns True if anything was added.
    """
    from .deform import Schedule, coarse_generic
    from .landmarks import TEMPLATE_COARSE_FACES

    before = set(generic.cache)
    patches(generic)
    for faces in {Schedule.default().coarse_faces, TEMPLATE_COARSE_FACES}:
        coarse_generic(generic, faces)
    generic_anchors(generic)
    generic_contacts(generic)  # the transfer keeps them by default: 2 s for the ICT model's 53 expressions
    return set(generic.cache) != before


def _upright(R, axes=np.eye(3)) -> tuple:
    """(rotation or None, what to say) for a head whose up (the found alignment ``R`` turns the generic's up,
    the middle column of its ``axes``, there) is along one of its file's axes other than +Y, glTF's up:
    Blender's STL and PLY are Z-up, and a .glb in the file's axes lies on its back in every glTF viewer. Where
    the face's forward is along an axis too, the rotation taking (its left, up, forward) to glTF's (+X, +Y, +Z)
    stands it upright as a parent node; else it is only said. An upright head looking along an axis other than
    +Z, glTF's front (a scan facing +X or -Z), is turned to face +Z the same way."""
    R = np.asarray(R, dtype=np.float64) @ np.asarray(axes, dtype=np.float64)  # the face's left, up, forward

    def snapped(v):
        k = int(np.argmax(np.abs(v)))
        return (np.eye(3)[k] * np.sign(v[k]), k) if abs(v[k]) >= 0.8 else (None, k)

    up, k = snapped(R @ [0.0, 1.0, 0.0])
    view, j = snapped(R @ [0.0, 0.0, 1.0])
    if up is None or (up[1] > 0 and (view is None or view[2] > 0)):
        return None, None
    if up[1] > 0:  # upright, but looking along another axis: glTF's front is +Z, an engine or Blender shows its back
        said = (f"the face looks along the file's {'+' if view[j] > 0 else '-'}{'XYZ'[j]} and glTF's front is +Z: "
                f"expressions.glb turns it to face +Z")
    else:
        axis = f"{'+' if up[k] > 0 else '-'}{'XYZ'[k]}"
        if view is None or abs(view @ up) > 0:
            return None, (f"the face's up is the file's {axis} and glTF's is +Y: expressions.glb keeps the file's "
                          f"axes, so glTF viewers and importers show the head "
                          f"{'upside down' if k == 1 else 'lying down'}; export the head Y-up (Blender: Up +Y) for an "
                          f"upright .glb")
        said = f"the face's up is the file's {axis} and glTF's is +Y: expressions.glb stands it upright"
    from .animation import head_axes

    M = head_axes(view, up).T  # rows: the face's left, up and forward in the file's axes, as animate's head frame
    return M, f"{said} with a parent node (its vertices and morph targets in the file's axes, as the other outputs)"


def _object_name(mesh: Mesh) -> str:
    """The glTF node's and mesh's name: an OBJ's first object (``o head``), as Blender names the object it
    imports from it; else "facexfer"."""
    import re

    from .obj import ObjTemplate

    if isinstance(mesh.template, ObjTemplate):
        found = re.search(rb"^o[ \t]+([^\r\n]*\S)", mesh.template.original, re.M)
        if found:
            return found.group(1).decode("utf-8", "replace")
    return "facexfer"


def check_save_options(format="obj", names="ict", unit="auto", topology="target") -> str:
    """Refuse what :meth:`TransferResult.save` would refuse of these options, before any work (a batch checks
    them before its first head); returns the format as ``save`` reads it (``"obj"``, ``"glb"``...).

    Raises
    ------
    FacexferError
        An unknown format, expression naming, unit or topology, named.
    """
    from .names import check_scheme
    from .units import check_unit

    if not isinstance(format, str):
        raise FacexferError(f"format must be a string such as 'obj' or 'glb'; got {type(format).__name__}")
    fmt = format.lower().lstrip(".")
    if fmt != "glb" and f".{fmt}" not in MESH_FORMATS:
        raise FacexferError(f"unknown output format {format!r}; expected glb or one of "
                            f"{', '.join(s.lstrip('.') for s in MESH_FORMATS)}")
    check_scheme(names)
    check_unit(unit)
    if not isinstance(topology, str) or topology not in TOPOLOGIES:
        raise FacexferError(f"unknown topology {topology!r}; expected one of {', '.join(TOPOLOGIES)} (whose "
                            f"vertices and faces the outputs have)")
    return fmt


def _as_generic(generic) -> GenericModel:
    if isinstance(generic, GenericModel):
        return generic
    if not isinstance(generic, (str, os.PathLike)):
        raise TypeError(f"generic must be a GenericModel or the path of its .npz; got {type(generic).__name__}")
    if str(generic) == "ict" and not Path(generic).exists():  # the command line's name for it
        raise FacexferError("generic 'ict': in Python the ICT generic is facexfer.ict.generic() (pass the model "
                            "it returns); 'ict' names it on the command line only")
    return GenericModel.load(generic)


def _as_mesh(target) -> Mesh:
    if isinstance(target, Mesh):
        return target
    if not isinstance(target, (str, os.PathLike)):
        raise TypeError(f"target must be a facexfer.Mesh or the path of a mesh file; got {type(target).__name__} "
                        f"(for arrays V, F: facexfer.Mesh(V, F))")
    return read_mesh(target)


def transfer(generic, target, expressions=None, refine_landmarks: bool = True, progress=False,
             landmarks=None, contacts: bool = True) -> TransferResult:
    """Give ``target`` the expressions of ``generic``.

    Parameters
    ----------
    generic : GenericModel or path to its .npz
    target : Mesh or path to a mesh file
        The individual's neutral face: any topology, pose and unit.
    expressions : list of str or str, optional
        Expression names, or one name (default: all of the generic's).
    refine_landmarks : bool
        Run the second landmark pass on the fitted model, which refits it (the paper's Fig. 5). Without
        it (or with ``landmarks`` given), the fit is still continued without its landmark term
        (:func:`facexfer.deform.release_landmarks`): the landmarks stay as they are.
    progress : bool or Progress
        Print a line per stage with its time.
    landmarks : (k, 3) array_like, optional
        Known landmarks on the target (skips detection), in the generic's landmark order. Refused
        (:class:`facexfer.landmarks.LandmarkError`) when some lie where others belong (a swap of the lips,
        the alae, the eye corners: :data:`GIVEN_ORDER`, the swap named), when they are not in the generic's
        arrangement (RMS over :data:`GIVEN_ARRANGEMENT` w_eye after the best similarity) or when one lies
        farther than :data:`GIVEN_SNAP` w_eye from the target (another frame or unit). A fit they stretch
        unevenly is flagged low confidence, as a detected one is.
    contacts : bool
        Close the gaps that the generic's expressions close across its openings (the lids in a blink, the
        lips where they press) to the same fraction on the individual (:func:`facexfer.transfer.contact_pairs`).
        On by default: measured by what an animator sees (the lid-centre points meet in ``eyeBlink``), it
        closes 82 of the benchmark's 96 eyes from detected landmarks, against 51 without (docs/method.md).
        ``False`` gives the plain deformation transfer.

    Returns
    -------
    TransferResult
    """
    prog = as_progress(progress)
    generic = _as_generic(generic)
    source, given = target, _as_mesh(target)
    # the stages fit the surface the mesh describes: a vertex split at a seam is one vertex there, a face
    # without area or repeated is left out, a face wound against its neighbours turned (the mesh as given
    # gets the results, every vertex in its order)
    target, copies, tolerated = fitting_surface(given)
    problem = target.surface_problem()
    if problem:  # before the stages meet it (their message could not say which file)
        raise MeshError(f"{'target' if isinstance(source, Mesh) else source}: {problem}")
    names = (generic.expression_names if expressions is None else  # each once: a name given twice is one solve
             list(dict.fromkeys(_name_list(expressions))))
    _check_expression_names(names, generic.expression_names)
    for note in tolerated:  # said once each: the fit sees a surface other than the file's faces
        prog.say(note)
    if target.is_noisy():  # said, since it changes the normals every stage compares with
        prog.say(f"the target is noisy ({target.surface_noise():.3f} of an edge length, above {NOISY}): its "
                 f"normals are averaged over {NOISY_RINGS} rings")
    # 1. landmarks
    with prog.stage("landmarks (first pass)"):
        first = _first_landmarks(generic, target, landmarks, source)
        # parts that are not skin (eyeballs, teeth, debris, a body or a stand apart from the head) are left out of
        # the fit; the landmarks found again on the skin alone, from the same alignment
        placed = fit_similarity(generic.landmark_positions(), first.positions).apply(generic.neutral.V)
        parts = separate_parts(target, first.faces, first.positions, first.alignment.R @ generic.axes[:, 1],
                               generic.eye_width(first.positions), generic.landmark_names, generic_points=placed)
        skin = target if parts is None else parts.skin
        if parts is not None:
            again = (_given_landmarks(generic, skin, landmarks) if landmarks is not None else
                     detect_landmarks(generic, skin, alignment=first.alignment))
            first = replace(again, residual=first.residual, low_confidence=first.low_confidence, reason=first.reason)
    if parts is not None:
        tolerated = tolerated + [parts.said()]
        prog.say(parts.said())
    # 2. elastic deformable model
    with prog.stage("fit"):
        fitted = fit(generic, skin, first.positions)
    final = first
    if refine_landmarks and landmarks is None:
        with prog.stage("landmarks (refinement pass)"):
            final = detect_landmarks(generic, skin, fitted.mesh, alignment=first.alignment)
            # the refinement pass does not align again: the first pass's verdict on the target stands
            final = replace(final, residual=first.residual, low_confidence=first.low_confidence,
                            reason=first.reason)
            # the fit it continued to find them is the refit: the model those landmarks were read off
            fitted = replace(final.refit, steps=fitted.steps + final.refit.steps)
    else:
        # no refinement pass to release the fit from its landmarks: release it here (docs/method.md)
        with prog.stage("fit (released from the landmarks)"):
            released = release_landmarks(generic, skin, fitted.mesh)
            fitted = replace(released, steps=fitted.steps + released.steps)
    spread = uneven_stretch(generic, fitted.mesh, skin, fitted.w_eye)
    # how far the refinement pass moved the landmarks: a fit the surface does not hold moves them on
    moved = (float(np.median(np.linalg.norm(final.positions - first.positions, axis=1))) / fitted.w_eye
             if final is not first else None)
    # the landmarks found on a face the benchmark shows is fitted less reliably are flagged; given ones too, since
    # landmarks misplaced or out of order stretch the fit as unevenly
    final = _judge_fit(spread, final, given=landmarks is not None, moved=moved)
    final = _judge_eyes(bare_eyes(generic, fitted.mesh, skin, fitted.w_eye), final, given=landmarks is not None)
    if final.low_confidence:  # said when it is known, on a line of its own, not only in the command's summary
        prog.say(f"low confidence: {final.reason}")
    missing = missing_openings(generic, fitted.mesh, skin, fitted.w_eye)
    if missing:  # said, since what the user will see in the opening expressions comes from it
        one = len(missing) == 1
        prog.say(f"the target is closed where the generic has {'an opening' if one else 'openings'} (near "
                 f"{', '.join(missing)}): expressions that open {'it' if one else 'them'} stretch the target's "
                 f"surface across, and those that close {'it' if one else 'them'} further (eyeBlink on a shut eye, "
                 f"mouthClose and the lip rolls on closed lips) fold it where the lids or lips would pass")
    # 3. deformation transfer onto the fitted generic, all expressions in one solve
    with prog.stage(f"deformation transfer ({counted(len(names), 'expression')})", key="deformation transfer"):
        dt = DeformationTransfer(generic.neutral.V, generic.neutral.F, fitted.mesh.V, anchors=generic_anchors(generic),
                                 w_eye=generic.w_eye)
        moved = transfer_generic_expressions(dt, generic, names, contacts=contacts)
        displacements = {n: X - fitted.mesh.V for n, X in zip(names, moved)}
    # 4. interpolation onto the individual (every vertex, parts too)
    with prog.stage("interpolation"):
        corr = correspond(fitted.mesh, target, fitted.w_eye)
        weights = coverage_weights(corr.distance, FALLOFF[0] * fitted.w_eye, FALLOFF[1] * fitted.w_eye)
        still, jaw = (parts.vertices("still"), parts.vertices("jaw")) if parts is not None else ((), ())
        weights[np.concatenate([still, jaw]).astype(np.int64)] = 0.0  # the closed parts move as themselves
        region = jaw_region(generic) if len(jaw) else None
        exprs = {}
        for i in range(0, len(names), INTERPOLATE_AT_ONCE):  # a large scan's displacements not held twice
            part = {n: displacements[n] for n in names[i:i + INTERPOLATE_AT_ONCE]}
            for n, D in interpolate_displacements(part, generic.neutral.F, corr, weights).items():
                if len(jaw) and len(region) and moves_jaw(n):  # the lower teeth as the jaw turns
                    R, t = jaw_motion(fitted.mesh.V, displacements[n], region)
                    D[jaw] = target.V[jaw] @ R.T + t - target.V[jaw]
                exprs[n] = given.V + (D[copies] if copies is not None else D)  # to every vertex as given
        if copies is not None:
            corr = Correspondence(corr.faces[copies], corr.bary[copies], corr.covered[copies], corr.distance[copies])
    if parts is not None:  # the landmarks' faces in the fitting surface's numbering, as without parts
        first, final = (replace(lm, faces=parts.skin_faces[lm.faces]) for lm in (first, final))
    first, final = _on_given_faces((first, final), target, given, copies)
    return TransferResult(target=given, landmarks=final, landmarks_first_pass=first, deformed=fitted.mesh,
                          fit=fitted, correspondence=corr, expressions=exprs, timings=dict(prog.timings),
                          generic_expressions=displacements, generic=generic, missing_openings=missing,
                          tolerated=tolerated, parts=[] if parts is None else parts.as_given(copies).parts,
                          uneven_stretch=spread)


def _on_given_faces(found, surface: Mesh, given: Mesh, index) -> tuple:
    """Landmarks (each of ``found``) on the fitting surface's faces, put on the faces of the mesh as given (the
    result's target): the surface leaves out faces without area or repeated, and turns faces wound against their
    neighbours, so its numbering and corner order can differ from the file's."""
    corners = given.F if index is None else index[given.F]  # the given faces on the welded vertices
    if corners.shape == surface.F.shape and np.array_equal(corners, surface.F):
        return tuple(found)
    # the faces with every corner among the landmarks' faces' corners: a few, found in one pass over the mesh
    wanted = np.unique(np.concatenate([surface.F[lm.faces] for lm in found]))
    candidates = np.flatnonzero(np.isin(corners, wanted).all(axis=1))
    keys = np.sort(corners[candidates], axis=1)
    out = []
    for lm in found:
        faces, bary = np.empty_like(lm.faces), np.empty_like(lm.barycentric)
        for k, (f, b) in enumerate(zip(lm.faces, lm.barycentric)):
            own = surface.F[f]
            same = int(candidates[np.flatnonzero((keys == np.sort(own)).all(axis=1))[0]])  # the first: the one kept
            faces[k] = same
            bary[k] = b[[int(np.flatnonzero(own == v)[0]) for v in corners[same]]]  # in the given face's order
        out.append(replace(lm, faces=faces, barycentric=bary))
    return tuple(out)


#: A fit is unsteady, and its landmarks flagged, where its uneven stretch over MAX_UNEVEN_STRETCH plus the refinement
#: pass's median landmark move (w_eye) over LANDMARKS_MOVED is above UNSTEADY: each alone is below its bound on
#: the benchmark's hard misses that the stretch does not flag (a bound chosen on the benchmark's 48 individuals and
#: checked on 30 others, docs/method.md).
LANDMARKS_MOVED, UNSTEADY = 0.015, 1.55


def _judge_fit(spread: float, found: Landmarks, given: bool = False, moved: float | None = None) -> Landmarks:
    """``found`` flagged low confidence, with the reason, where the fit stretched the generic's face more
    unevenly (``spread``, :func:`facexfer.deform.uneven_stretch`) than :data:`facexfer.deform.MAX_UNEVEN_STRETCH`
    (a strong identity, a face out of the generic's kind, a fit that slid; with ``given`` landmarks, also
    landmarks misplaced or given out of order), or where that stretch and how far the refinement pass moved the
    landmarks (``moved``: their median move, w_eye) are both near their bounds (:data:`UNSTEADY`)."""
    unsteady = moved is not None and spread / MAX_UNEVEN_STRETCH + moved / LANDMARKS_MOVED > UNSTEADY
    if spread <= MAX_UNEVEN_STRETCH and not unsteady:
        return found
    what = (f"the fit stretched the generic's face unevenly (the log area change of its face near the "
            f"landmarks spreads by {spread:.3f}, over {MAX_UNEVEN_STRETCH})" if spread > MAX_UNEVEN_STRETCH else
            f"the fit stretched the generic's face unevenly (by {spread:.3f}) and the refinement pass moved the "
            f"landmarks by a median {moved:.3f} w_eye: together over {UNSTEADY} of their bounds ({MAX_UNEVEN_STRETCH} "
            f"and {LANDMARKS_MOVED}), the fit is not held by the surface")
    reason = (f"{what}: landmarks misplaced or in another order than the generic's do that, and on faces this far "
              f"from the generic's shape the benchmark measures the fit less accurate; check the given landmarks"
              if given else
              f"{what}: on faces this far from the generic's shape the benchmark measures the landmarks and the fit "
              f"less accurate; check the landmarks, or give them")
    return replace(found, low_confidence=True, reason="; ".join(filter(None, [found.reason, reason])))


def _judge_eyes(bare: dict, found: Landmarks, given: bool = False) -> Landmarks:
    """``found`` flagged low confidence where the target has no surface around an eye (:func:`facexfer.deform.
    bare_eyes`): the lids are fitted onto a hole's rim, and (unless ``given``) the eye corners, which the eye
    width every length is measured in comes from, are guessed."""
    if not bare:
        return found
    eyes = " and ".join(f"{'the left' if k.endswith('_l') else 'the right'} eye ({share:.0%} of the generic's lids "
                        f"there lie off it)" for k, share in bare.items())
    guessed = ("" if given else ", and the eye corners (the eye width every length is measured in) are guessed")
    reason = (f"the target has no surface around {eyes}: a hole where a scan's eyes did not reconstruct? The lids "
              f"are fitted onto its rim, so the blinks move the rim{guessed}; fill the hole"
              + ("" if given else ", or give the landmarks"))
    return replace(found, low_confidence=True, reason="; ".join(filter(None, [found.reason, reason])))


def _first_landmarks(generic, target, landmarks, source) -> Landmarks:
    """The first pass's landmarks: detected (a refusal names the file the target came from) or given."""
    if landmarks is not None:
        return _given_landmarks(generic, target, landmarks)
    try:
        return detect_landmarks(generic, target)
    except LandmarkError as exc:
        if isinstance(source, Mesh):
            raise
        raise LandmarkError(f"{source}: {exc}") from None


def _name_list(expressions) -> list:
    """``expressions`` (a name, or names) as a list of names, or a FacexferError saying what it got."""
    if isinstance(expressions, str):  # one name, not its letters
        return [expressions]
    try:
        names = list(expressions)
    except TypeError:
        raise FacexferError(f"expressions must be None (all), a name, or a list of names; got "
                            f"{type(expressions).__name__}") from None
    bad = [n for n in names if not isinstance(n, str)]
    if bad:
        raise FacexferError(f"expressions must be names (strings); got {bad[0]!r} ({type(bad[0]).__name__})")
    return names


#: Given landmarks must lie this close to the target (w_eye of the generic placed on them) ...
GIVEN_SNAP = 0.25
#: ... and in the generic's arrangement: the RMS distance after the best similarity, in the eye width of the generic
#: placed on them (a swap changes the given points' own), at most this. The true landmarks of the 48 benchmark
#: individuals read 0.05-0.29 (sigma 2.5 the most; 0.05-0.44 in their own eye width); all of the generic's own in
#: reverse order 2.26.
GIVEN_ARRANGEMENT = 0.5
#: ... and in the generic's order: each cycle of the cheapest assignment of the given points to the generic's places
#: (squared distances) must cost at least this share of those landmarks in their own order. On the true landmarks of
#: the 48 benchmark individuals the cheapest assignment is their own order every time. On the generic's landmarks
#: with random misplacement of 0.15 w_eye per axis (0.26 in all, the worst individuals' arrangement error), 0 of 200
#: sets are refused and 20-30 of 30 with a swap of the lips, the alae, subnasale and upper lip or chin and lower lip
#: are; at 0.2 per axis, 2 of 200 and 12-28 of 30.
GIVEN_ORDER = 0.2


def _check_expression_names(names, known, owner: str = "the generic") -> None:
    """Raise FacexferError naming each unknown expression with the known names closest to it (a case or
    spelling slip is the usual cause), and how many ``owner`` (the generic, or a result) has."""
    import difflib
    import re

    unknown = [n for n in names if n not in known]
    if not unknown:
        return
    from .names import ARKIT, arkit_name

    by_case = {k.lower(): k for k in known}
    theirs = {}  # an ARKit or Live Link name (any case) -> the generic's shapes it is made of
    for k in known:
        a = arkit_name(k) or (k[:-2] if k[-2:] in ("_L", "_R") and k[:-2] in ARKIT else None)  # or its halves
        if a:
            theirs.setdefault(a.lower(), []).append(k)
    said = []
    for n in unknown:
        if n.lower() in theirs and n.lower() not in by_case:
            mine = theirs[n.lower()]
            said.append(f"{n!r} (an ARKit or Live Link name: {owner}'s is {' with '.join(map(repr, mine))}"
                        + ("; expressions are chosen by the generic's names, and --names arkit or livelink writes "
                           "them with the other names)" if owner == "the generic" else ")"))
            continue
        parts = [p for p in re.split(r"[\s,;]+", n) if p]
        if len(parts) > 1 and all(p in known for p in parts):  # several names in one string
            said.append(f"{n!r} (several names in one: give them as a list, or comma-separated on the command "
                        f"line: {','.join(parts)})")
            continue
        close = ([by_case[n.lower()]] if n.lower() in by_case else
                 difflib.get_close_matches(n, known, n=3, cutoff=0.6))
        said.append(f"{n!r}" + (f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""))
    shown = ", ".join(known[:6]) + (", ..." if len(known) > 6 else "")
    where = " (GenericModel.expression_names lists them all)" if owner == "the generic" else ""
    raise FacexferError(f"unknown expression{'s' if len(unknown) > 1 else ''} {', '.join(said)}; {owner} has "
                        f"{len(known)}: {shown}{where}")


def _check_order(names: list, cost: np.ndarray) -> None:
    """Refuse given landmarks that lie where others belong: ``cost[i, j]`` the squared distance (w_eye) from
    given landmark i to where the placed generic puts landmark j. The cheapest assignment of the given points to
    the generic's places is found; each of its cycles (landmarks that take each other's places) is judged on its
    own landmarks, so that the others' misplacement does not hide it: one that costs under :data:`GIVEN_ORDER` of
    those landmarks in their own order means they were given out of order (a swap of the lips, the alae...)."""
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(cost)
    to = dict(zip(rows.tolist(), cols.tolist()))
    seen, said = set(), []
    for i in to:
        if to[i] == i or i in seen:
            continue
        cycle = [i]
        while to[cycle[-1]] != i:
            cycle.append(to[cycle[-1]])
        seen.update(cycle)
        if cost[cycle, [to[k] for k in cycle]].sum() >= GIVEN_ORDER * cost[cycle, cycle].sum():
            continue
        said.append(f"{names[cycle[0]]} and {names[cycle[1]]} are swapped" if len(cycle) == 2 else
                    "; ".join(f"{names[k]} lies where {names[to[k]]} belongs" for k in cycle))
    if said:
        raise LandmarkError(f"the given landmarks look out of order: {'; '.join(said)} (after the best similarity "
                            f"onto the generic's); give them in the generic's order: {', '.join(names)}")


def _given_landmarks(generic: GenericModel, target: Mesh, positions) -> Landmarks:
    from .geometry import closest_points, fit_similarity

    P = generic.check_landmarks(positions)
    S = fit_similarity(generic.landmark_positions(), P)
    placed = S.apply(generic.landmark_positions())
    # lengths in the eye width of the generic placed on them: two landmarks swapped change the given points' own
    w = generic.eye_width(placed)
    cost = np.sum((P[:, None, :] - placed[None, :, :]) ** 2, axis=2) / w ** 2  # given i -> where landmark j belongs
    _check_order(generic.landmark_names, cost)
    rms = float(np.sqrt(np.mean(np.diag(cost))))
    if rms > GIVEN_ARRANGEMENT:
        raise LandmarkError(f"the given landmarks are not in the generic's arrangement: {rms:.2f} w_eye apart (RMS) "
                            f"after the best similarity, at most {GIVEN_ARRANGEMENT} expected; check their order, "
                            f"which must be the generic's: {', '.join(generic.landmark_names)}")
    hit = closest_points(P, target)
    far = np.flatnonzero(hit.distance > GIVEN_SNAP * w)
    if len(far):
        k = int(far[np.argmax(hit.distance[far])])
        raise LandmarkError(f"the given landmark {generic.landmark_names[k]} lies {hit.distance[k] / w:.2f} w_eye from "
                            f"the target's surface (at most {GIVEN_SNAP} expected; {len(far)} of {len(P)} are that "
                            f"far): are the landmarks in the target's frame and unit?")
    return Landmarks(names=list(generic.landmark_names), positions=hit.points, faces=hit.faces, barycentric=hit.bary,
                     errors=np.zeros(len(P)), alignment=fit_similarity(generic.landmark_positions(), P), residual=0.0)
