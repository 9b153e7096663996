"""The exceptions facexfer raises at its API boundary.

Every error a user can cause is one of these, with a message that names the
input (file or argument), what is wrong with it, and what was expected.
"""

from __future__ import annotations


class FacexferError(Exception):
    """Base class of every error facexfer raises on purpose."""


class MeshError(FacexferError, ValueError):
    """A mesh (arrays or file contents) is not a valid triangle mesh."""


class MeshFileError(MeshError, OSError):
    """A mesh file is missing, unreadable, of an unknown format, or malformed."""


class ModelFileError(FacexferError, ValueError):
    """A generic-model file is missing, not a facexfer model, truncated or of another version."""


class ModelDataError(FacexferError, ValueError):
    """A source folder (e.g. the ICT Face Model) is missing files or holds inconsistent meshes."""


class SolverError(FacexferError, ValueError):
    """A linear system cannot be factored as asked."""


class NotPositiveDefiniteError(SolverError):
    """The matrix given to the Cholesky solver is not symmetric positive definite."""


class OutputError(FacexferError, OSError):
    """An output path cannot be written: its folder is not writable, or something that facexfer did not
    write is in the way."""


class DownloadError(FacexferError, OSError):
    """A download failed, or what arrived does not match its checksum."""
