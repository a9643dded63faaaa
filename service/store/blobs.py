"""Where the replicas find each object's files (mesh, view previews, bank): the bank store.

Two stores with one interface, chosen by ``Settings.bank_store_url``:

* ``FolderStore`` (unset): ``data_dir`` itself is the store, one box's folder or a folder every replica mounts,
  so publishing and fetching have nothing to copy.
* ``S3Store`` (``s3://bucket/prefix``): every file is also kept in S3-compatible object storage through boto3,
  under ``<prefix>/objects/<id>/...`` (the same relative paths as ``DataLayout``), and ``data_dir`` is the
  replica's own cache. A PUT is atomic (a key is absent or complete, multipart uploads included) and a
  download lands in a temp file renamed into place, so neither side ever sees half a file.

Store failures (unreachable, refused, misconfigured) raise ``BankStoreUnavailable`` (a 503); a key that does
not exist is an answer (``fetch`` returns False), not an error.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.atomic import atomic_write
from service.config import parse_store_url
from service.errors import BankStoreUnavailable
from service.store.files import DataLayout

if TYPE_CHECKING:
    from service.config import Settings

log = logging.getLogger(__name__)

# S3's bucket naming rules (3..63 lower-case letters, digits, dots, hyphens), checked before any request.
# A store that does not answer fails a request within seconds (then 503), rather than holding it.
CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 60.0
RETRY_ATTEMPTS = 3
# Codes S3 (and MinIO, Ceph, moto) give a key or bucket that does not exist.
_MISSING = {"404", "NoSuchKey", "NotFound"}


class FolderStore:
    """``data_dir`` is the bank store: every file is already where every replica reads it."""

    is_cache = False  # the folder is the store itself: only a DELETE removes files from it

    def check(self) -> None:
        """Nothing to reach."""

    def publish(self, path: Path) -> None:
        """The file at ``path`` is already published."""

    def publish_folder(self, folder: Path) -> None:
        """The files in ``folder`` are already published."""

    def fetch(self, path: Path) -> bool:
        """Whether the file is there (nothing to download)."""
        return path.is_file()

    def remove_object(self, object_id: str) -> None:
        """Nothing beyond the folder, which ``DataLayout.remove_object`` removes."""


class S3Store:
    """Every object's files in an S3-compatible bucket; the local ``data_dir`` is this replica's cache."""

    is_cache = True  # files of deleted objects are dropped from it (Runtime.sync_served)

    def __init__(self, layout: DataLayout, url: str, *, endpoint_url: str | None = None, client: Any = None):
        """boto3 is imported here only: one box never needs it. Credentials come from boto3's standard chain
        (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, a profile, an instance or pod role)."""
        self.layout = layout
        self.url = url
        self.bucket, self.prefix = parse_store_url(url)
        if client is None:
            try:
                import boto3
                from botocore.config import Config
            except ModuleNotFoundError as exc:
                raise ModuleNotFoundError(f"POSEBANK_BANK_STORE_URL needs boto3: pip install 'posebank[s3]' "
                                          f"({exc})", name=exc.name) from exc
            config = Config(connect_timeout=CONNECT_TIMEOUT_S, read_timeout=READ_TIMEOUT_S,
                            retries={"max_attempts": RETRY_ATTEMPTS, "mode": "standard"})
            client = boto3.client("s3", endpoint_url=endpoint_url, config=config)
        self.client = client

    # ------------------------------------------------------------------ keys
    def key(self, path: Path) -> str:
        """The key of a file in ``data_dir/objects``: its path relative to ``data_dir``, under the prefix."""
        relative = Path(path).relative_to(self.layout.data_dir)
        if relative.parts[:1] != ("objects",):
            raise ValueError(f"{path} is not an object's file")
        return "/".join(filter(None, (self.prefix, relative.as_posix())))

    def object_prefix(self, object_id: str) -> str:
        return self.key(self.layout.object_dir(object_id)) + "/"

    # ------------------------------------------------------------------ operations
    def check(self) -> None:
        """Start-up: the bucket answers with these credentials (else ``BankStoreUnavailable``)."""
        with _store_errors(f"checking bucket {self.bucket!r}", self.url):
            self.client.head_bucket(Bucket=self.bucket)

    def publish(self, path: Path) -> None:
        """Upload the local file ``path`` to its key; once this returns every replica can fetch all of it."""
        with _store_errors(f"uploading {self.key(path)}", self.url):
            self.client.upload_file(str(path), self.bucket, self.key(path))

    def publish_folder(self, folder: Path) -> None:
        """Upload every file in ``folder`` (an object's view previews), one key each."""
        for path in sorted(folder.iterdir()):
            if path.is_file():
                self.publish(path)

    def fetch(self, path: Path) -> bool:
        """Make ``path`` local: True when it is (already cached, or downloaded now, whole: temp file + rename),
        False when the store has no such key."""
        if path.is_file():
            return True
        key = self.key(path)
        with _store_errors(f"downloading {key}", self.url):
            try:
                atomic_write(path, lambda handle: self.client.download_fileobj(self.bucket, key, handle))
            except Exception as exc:
                if _error_code(exc) in _MISSING:
                    return False
                raise
        log.info("downloaded %s from the bank store", key)
        return True

    def remove_object(self, object_id: str) -> None:
        """Delete every key of the object (its mesh, previews and bank)."""
        prefix = self.object_prefix(object_id)
        with _store_errors(f"deleting {prefix}", self.url):
            pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix)
            for page in pages:
                keys = [{"Key": item["Key"]} for item in page.get("Contents", [])]
                if keys:  # at most 1,000 a page, as delete_objects takes
                    answer = self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": keys, "Quiet": True})
                    if answer.get("Errors"):
                        raise BankStoreUnavailable(f"the bank store kept {len(answer['Errors'])} key(s) under "
                                                   f"{prefix}: {answer['Errors'][0]}")


@contextmanager
def _store_errors(doing: str, url: str) -> Iterator[None]:
    """Turns boto3's errors (botocore's, s3transfer's) inside it into ``BankStoreUnavailable``; others pass."""
    try:
        yield
    except BankStoreUnavailable:
        raise
    except Exception as exc:
        if not _is_boto_error(exc):
            raise
        raise BankStoreUnavailable(f"the bank store {url} is unavailable ({doing}: {exc}); retry later") from exc


def _is_boto_error(exc: BaseException) -> bool:
    module = type(exc).__module__
    return module.startswith(("botocore", "boto3", "s3transfer"))


def _error_code(exc: BaseException) -> str | None:
    """The S3 error code of a botocore ``ClientError`` (``'404'`` for a HEAD of a missing key)."""
    response = getattr(exc, "response", None)
    return response.get("Error", {}).get("Code") if isinstance(response, dict) else None


def open_store(settings: Settings, layout: DataLayout) -> FolderStore | S3Store:
    """The bank store ``settings`` name: S3 with a ``bank_store_url``, else the folder."""
    if settings.bank_store_url is None:
        return FolderStore()
    return S3Store(layout, settings.bank_store_url, endpoint_url=settings.s3_endpoint_url)
