"""Typed errors. Each carries a stable machine-readable ``code`` and the HTTP status it maps to."""

from __future__ import annotations


class PosebankError(Exception):
    """Base of every error posebank raises on purpose."""

    code = "internal_error"
    http_status = 500

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class InvalidInput(PosebankError):
    code = "invalid_input"
    http_status = 422


class PayloadTooLarge(InvalidInput):
    code = "payload_too_large"
    http_status = 413


class InvalidImage(InvalidInput):
    code = "invalid_image"


class ImageTooLarge(PayloadTooLarge):
    """More pixels than ``Settings.max_image_pixels`` (found from the header, before decoding)."""

    code = "image_too_large"


class InvalidBBox(InvalidInput):
    code = "invalid_bbox"


class InvalidIntrinsics(InvalidInput):
    code = "invalid_intrinsics"


class InvalidMask(InvalidInput):
    code = "invalid_mask"


class MeshError(InvalidInput):
    code = "invalid_mesh"


class UnsupportedMeshFormat(MeshError):
    code = "unsupported_mesh_format"


class NotAMesh(MeshError):
    code = "not_a_mesh"


class EmptyMesh(MeshError):
    code = "empty_mesh"


class NonFiniteVertices(MeshError):
    code = "non_finite_vertices"


class ZeroExtent(MeshError):
    code = "zero_extent"


class TooManyFaces(MeshError):
    code = "too_many_faces"


class InvalidArchive(MeshError):
    """A ``.zip`` mesh upload that is unreadable, unsafe (paths leaving it, links), too large, or holds no
    mesh or several."""

    code = "invalid_archive"


class ObjectNotFound(PosebankError):
    code = "object_not_found"
    http_status = 404


class NoObjects(PosebankError):
    code = "no_objects"
    http_status = 409


class ObjectNotReady(NoObjects):
    code = "object_not_ready"


class ModelError(PosebankError):
    """The feature model directory is missing, malformed or unusable."""

    code = "model_error"
    http_status = 500


class BankMismatch(PosebankError):
    """A template bank was built with another feature model (hash differs)."""

    code = "bank_model_mismatch"
    http_status = 409


class NotReady(PosebankError):
    code = "not_ready"
    http_status = 503


class Overloaded(PosebankError):
    code = "overloaded"
    http_status = 503


class QueueFull(Overloaded):
    code = "job_queue_full"


class StoreUnavailable(PosebankError):
    """Replicas: the PostgreSQL database cannot be reached (``/pose`` of served objects goes on without it)."""

    code = "store_unavailable"
    http_status = 503


class BankStoreUnavailable(StoreUnavailable):
    """Replicas with an S3 bank store: the store cannot be reached or refuses a request (``/pose`` of served
    objects goes on: their banks are in the local cache)."""

    code = "bank_store_unavailable"


class RenderError(PosebankError):
    code = "render_error"
    http_status = 500
