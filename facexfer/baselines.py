"""What facexfer is compared with in the benchmark, run in the same process on the same targets.

- ``ideal_similarity_landmarks``: the generic's landmarks mapped by the best similarity onto the TRUE
  landmarks, snapped to the target: the start any landmark detector must beat.
- ``naive_transfer``: each target vertex takes the displacement of its nearest generic vertex after a
  landmark similarity alignment.
- ``peer_fit``: other non-rigid registration code (MeshMonk 0.3.0, trimesh's non-rigid ICP), optional
  benchmark dependencies, from the same landmark alignment.
"""

from __future__ import annotations

import numpy as np

from .generic import GenericModel
from .geometry import closest_points, fit_similarity
from .mesh import Mesh

__all__ = ["ideal_similarity_landmarks", "naive_transfer", "PEERS", "peer_fit", "peer_available"]


def ideal_similarity_landmarks(generic: GenericModel, target: Mesh, true_landmarks) -> np.ndarray:
    """Generic landmarks under the least-squares similarity onto ``true_landmarks``, snapped to ``target``."""
    sim = fit_similarity(generic.landmark_positions(), true_landmarks)
    return closest_points(sim.apply(generic.landmark_positions()), target).points


def naive_transfer(generic: GenericModel, target: Mesh, landmarks, names=None) -> dict[str, np.ndarray]:
    """Displacement copying: name -> (n_target, 3) displacement of every target vertex.

    The generic is aligned to ``landmarks`` (k, 3) by a similarity; each target vertex copies the
    (similarly transformed) expression displacement of its nearest aligned generic vertex.
    """
    from scipy.spatial import cKDTree

    sim = fit_similarity(generic.landmark_positions(), landmarks)
    nearest = cKDTree(sim.apply(generic.neutral.V)).query(target.V)[1]
    names = generic.expression_names if names is None else names
    return {name: sim.apply_vectors(generic.expressions[name][nearest] - generic.neutral.V[nearest])
            for name in names}


# -- peers -------------------------------------------------------------------

PEERS = ("meshmonk_pyramid", "meshmonk_nonrigid", "trimesh_amberg", "trimesh_sumner")


def peer_available(peer: str) -> bool:
    try:
        if peer.startswith("meshmonk"):
            import meshmonk  # noqa: F401
        else:
            import trimesh  # noqa: F401
    except ImportError:
        return False
    return True


def _features(mesh_V, F):
    m = Mesh(mesh_V, F)
    return np.hstack([m.V, m.vertex_normals()]).astype(np.float32)


def peer_fit(peer: str, template_V, template_F, landmark_faces, landmark_bary, target: Mesh, landmarks,
             w_eye: float) -> np.ndarray:
    """Fit ``template`` (already in the target frame) onto ``target`` with a peer; returns (n, 3).

    Every peer starts from the same similarity alignment of the template landmarks onto
    ``landmarks``. MeshMonk's parameters assume millimetres and trimesh's assume a unit-ish
    bounding box, so the problem is rescaled to an eye width of 30 mm for MeshMonk and handed to
    trimesh as is (it rescales by the source's bounding-box diagonal itself); results are mapped back.
    """
    tpl = Mesh(template_V, template_F)
    lm_src = np.einsum("kc,kcd->kd", landmark_bary, tpl.V[tpl.F[landmark_faces]])
    sim = fit_similarity(lm_src, landmarks)
    V0 = sim.apply(tpl.V)
    if peer.startswith("meshmonk"):
        import meshmonk

        k = 30.0 / w_eye  # to millimetres of a typical face
        kwargs = dict(floating_features=_features(V0 * k, tpl.F), target_features=_features(target.V * k, target.F),
                      floating_faces=tpl.F.astype(np.int32), target_faces=target.F.astype(np.int32),
                      floating_flags=np.ones(len(V0), np.float32), target_flags=np.ones(target.n_vertices, np.float32))
        run = meshmonk.pyramid_register if peer == "meshmonk_pyramid" else meshmonk.nonrigid_register
        result = run(**kwargs)
        return np.asarray(result.aligned_features[:, :3], dtype=np.float64) / k
    if peer.startswith("trimesh"):
        import trimesh
        import trimesh.registration as reg

        source = trimesh.Trimesh(V0, tpl.F, process=False)
        tgt = trimesh.Trimesh(target.V, target.F, process=False)
        run = reg.nricp_amberg if peer == "trimesh_amberg" else reg.nricp_sumner
        return np.asarray(run(source, tgt, source_landmarks=(landmark_faces, landmark_bary),
                              target_positions=np.asarray(landmarks)), dtype=np.float64)
    raise ValueError(f"unknown peer {peer!r}; expected one of {', '.join(PEERS)}")
