"""facexfer: give any 3D face mesh a full set of facial expressions, automatically.

The pipeline follows Xiang, Ju, Holt and Shang, "Facial Expression Transferring
with a Deformable Model": landmark detection, an elastic deformable fit of a
generic face onto the individual, deformation transfer of every expression,
and interpolation onto the individual's own mesh.
"""

import sys

from .errors import (DownloadError, FacexferError, MeshError, MeshFileError, ModelDataError, ModelFileError,
                     NotPositiveDefiniteError, OutputError, SolverError)
from .generic import GenericModel, build_generic
from .io import read_mesh, write_mesh
from .mesh import Mesh, validate_mesh
from .solver import CholeskySolver, solve_spd
from .landmarks import Landmarks, detect_landmarks
from .deform import fit
from .pipeline import TransferResult
from .pipeline import transfer as _pipeline_transfer
from .capture import Capture, read_capture
from .animation import Animation, animate

__version__ = "0.1.0.dev0"

__all__ = [
    "transfer", "TransferResult", "animate", "Animation", "read_capture", "Capture", "detect_landmarks", "Landmarks", "fit",
    "Mesh", "validate_mesh", "read_mesh", "write_mesh", "GenericModel", "build_generic", "CholeskySolver", "solve_spd",
    "FacexferError", "MeshError", "MeshFileError", "ModelFileError", "ModelDataError", "SolverError",
    "NotPositiveDefiniteError", "DownloadError", "OutputError",
]


class _CallableModule(type(sys)):
    """``facexfer.transfer``: stage 3's module, which is also called as the pipeline function.

    The package's front door is ``facexfer.transfer(generic, target)``, and its stage-3 module has the
    same name; a plain function there would hide the module (``import facexfer.transfer as t`` would give
    the function), so the module itself is made callable.
    """

    def __call__(self, *args, **kwargs):
        return _pipeline_transfer(*args, **kwargs)

    def __reduce__(self):  # pickled by name, as a function is (a process pool, Dask)
        return _import_module, (self.__name__,)


def _import_module(name):
    import importlib

    return importlib.import_module(name)


def _callable_transfer_module():
    import inspect

    module = sys.modules[__name__ + ".transfer"]
    if not isinstance(module, _CallableModule):
        module.__class__ = _CallableModule
        module.__signature__ = inspect.signature(_pipeline_transfer)  # help(), Jupyter's tooltip
        module.__doc__ = ("facexfer.transfer(generic, target, ...): the whole pipeline (facexfer.pipeline.transfer), "
                          "and stage 3's module (below its parameters).\n\n" + (inspect.getdoc(_pipeline_transfer) or "")
                          + "\n\n" + "-" * 70 + "\n\nThe module facexfer.transfer\n\n" + (module.__doc__ or ""))
    return module


#: ``facexfer.transfer(generic, target)`` runs the pipeline; ``facexfer.transfer.DeformationTransfer`` is stage 3.
transfer = _callable_transfer_module()

#: Modules loaded on first use (``facexfer.synth.make_individual`` after ``import facexfer``), so that the
#: package itself imports only what the pipeline needs.
#: Every public module of the package is one (``facexfer.batch.run_batch``, ``facexfer.quality.assess``, ...).


def __getattr__(name):
    import importlib.util

    if not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
