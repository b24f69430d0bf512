"""Checks of a checkpoint file: the failures RAM users hit most, then a strict layout load.

In the order they run (each failure is one ``InputError`` line naming the file and the fix):

1. ``sniff``: not the checkpoint at all. A git-lfs pointer file saved instead of the weights
   (torch then says "invalid load key, 'v'", upstream RAM issue #17), an HTML page, an empty
   file, or a truncated download ("3.00 of 3.01 GB", upstream issue #105): shorter than the size
   the hub reports, or a zip archive without its end record.
2. the hub's hash: sha256 (LFS files) or git blob sha1 (small files) equal to the hub's ETag.
3. ``check_layout``: the file loads with ``torch.load(weights_only=True)`` and loads strictly
   into the architecture the spec fixes (tagmap.taggers.ram.checkpoint.load_into_model): every
   tagging-path tensor consumed, none missing, shapes equal, stored buffers equal to the
   computed ones; RAM's captioning parts ignored by name. A RAM++ file given as RAM (or the
   reverse) is named as such.
"""

from __future__ import annotations

import hashlib
import re
import zipfile
from pathlib import Path

from tagmap.errors import InputError

LFS_POINTER_PREFIX = b"version https://git-lfs.github.com/spec/"
USUAL_CAUSES = (
    "the usual causes are a truncated download (upstream RAM issue #105) or a git-lfs pointer file "
    "saved instead of the checkpoint (\"invalid load key, 'v'\", upstream issue #17)"
)


def human_size(n: int, unit_of: int | None = None) -> str:
    """Bytes as GB / MB / kB (the unit chosen by ``unit_of``, default ``n``), two decimals."""
    ref = unit_of if unit_of is not None else n
    for factor, unit in ((1e9, "GB"), (1e6, "MB"), (1e3, "kB")):
        if ref >= factor:
            return f"{n / factor:.2f} {unit}"
    return f"{n} bytes"


def size_pair(have: int, want: int) -> str:
    """``3.00 of 3.01 GB``: both in the unit of the expected size."""
    return f"{human_size(have, want).rsplit(' ', 1)[0]} of {human_size(want)}"


def parse_lfs_pointer(head: bytes) -> dict[str, str] | None:
    """``{"oid": "sha256:...", "size": "..."}`` when ``head`` is a git-lfs pointer file."""
    if not head.startswith(LFS_POINTER_PREFIX):
        return None
    fields = {}
    for line in head.decode("utf-8", "replace").splitlines():
        key, _, value = line.partition(" ")
        fields[key] = value.strip()
    return fields


def sniff(path: str | Path, expected_size: int | None, fix: str) -> None:
    """Raise one InputError line when ``path`` is plainly not a complete checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found; {fix}")
    size = path.stat().st_size
    with path.open("rb") as handle:
        head = handle.read(1024)
    pointer = parse_lfs_pointer(head)
    if pointer is not None:
        real = pointer.get("size", "")
        real_text = f" of a {human_size(int(real))} file" if real.isdigit() else ""
        raise InputError(
            f"{path}: is a git-lfs pointer file ({size} bytes{real_text}, {pointer.get('oid', 'no oid')}), "
            f"not the checkpoint; torch would fail with \"invalid load key, 'v'\" (upstream RAM issue #17); {fix}"
        )
    if size == 0:
        raise InputError(f"{path}: is empty; {fix}")
    if head.lstrip()[:15].lower().startswith((b"<!doctype html", b"<html")):
        raise InputError(f"{path}: is an HTML page (a login or error page saved instead of the checkpoint); {fix}")
    if expected_size is not None and size != expected_size:
        if size < expected_size:
            raise InputError(
                f"{path}: truncated download: {size_pair(size, expected_size)} (upstream RAM issue #105); {fix}"
            )
        raise InputError(f"{path}: {human_size(size)} but the model file is {human_size(expected_size)}; {fix}")
    if head.startswith(b"PK\x03\x04") and not zipfile.is_zipfile(path):
        raise InputError(
            f"{path}: truncated download: a zip archive without its end record ({human_size(size)}; "
            f"upstream RAM issue #105); {fix}"
        )
    if not head.startswith((b"PK\x03\x04", b"\x80")):
        raise InputError(f"{path}: not a torch checkpoint ({human_size(size)}); {USUAL_CAUSES}; {fix}")


def git_blob_sha1(path: str | Path) -> str:
    """The git blob id of a file (the hub's ETag for files not stored in LFS)."""
    path = Path(path)
    digest = hashlib.sha1()
    digest.update(b"blob %d\0" % path.stat().st_size)
    with path.open("rb") as handle:
        while block := handle.read(1 << 22):
            digest.update(block)
    return digest.hexdigest()


def matches_hub_etag(path: str | Path, etag: str, sha256: str) -> bool | None:
    """Whether the file's content is the one the hub's ETag names: True / False, or None when the
    ETag is neither a sha256 (LFS) nor a git blob sha1 (cannot tell)."""
    etag = etag.strip('"').removeprefix("W/").strip('"').lower()
    if re.fullmatch(r"[0-9a-f]{64}", etag):
        return etag == sha256
    if re.fullmatch(r"[0-9a-f]{40}", etag):
        return etag == git_blob_sha1(path)
    return None
