"""facexfer: give any 3D face mesh a full set of facial expressions, automatically.

The pipeline follows Xiang, Ju, Holt and Shang, "Facial Expression Transferring
with a Deformable Model": landmark detection, an elastic deformable fit of a
generic face onto the individual, deformation transfer of every expression,
and interpolation onto the individual's own mesh.
"""

from .errors import (DownloadError, FacexferError, MeshError, MeshFileError, ModelDataError, ModelFileError,
                     NotPositiveDefiniteError, OutputError, SolverError)
from .generic import GenericModel, build_generic
from .io import read_mesh, write_mesh
from .mesh import Mesh, validate_mesh
from .solver import CholeskySolver, solve_spd
from .landmarks import Landmarks, detect_landmarks
from .deform import fit
from .pipeline import TransferResult, transfer
from .capture import Capture, read_capture
from .animation import Animation, animate

__version__ = "0.1.0.dev0"

__all__ = [
    "transfer", "TransferResult", "animate", "Animation", "read_capture", "Capture", "detect_landmarks", "Landmarks", "fit",
    "Mesh", "validate_mesh", "read_mesh", "write_mesh", "GenericModel", "build_generic", "CholeskySolver", "solve_spd",
    "FacexferError", "MeshError", "MeshFileError", "ModelFileError", "ModelDataError", "SolverError",
    "NotPositiveDefiniteError", "DownloadError", "OutputError",
]

#: Modules loaded on first use (``facexfer.synth.make_individual`` after ``import facexfer``), so that the
#: package itself imports only what the pipeline needs. ``facexfer.transfer`` is the pipeline function; its
#: stage-3 module is ``from facexfer.transfer import DeformationTransfer``.
#: Every public module of the package is one (``facexfer.batch.run_batch``, ``facexfer.quality.assess``, ...).


def __getattr__(name):
    import importlib.util

    if not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
