"""Downloads through ``huggingface_hub``, into its own cache, resumable across runs.

Everything a Hugging Face user sets up applies: ``HF_HOME`` / ``HF_HUB_CACHE`` (where the files
go), ``HF_ENDPOINT`` (a mirror), ``HF_TOKEN`` or ``huggingface-cli login`` (private or gated
repositories), ``HF_HUB_OFFLINE`` (no network: only what the cache holds), proxies.

Small files go through ``hf_hub_download`` as they are. A checkpoint (GBs) is fetched by
``fetch_resumable``: the hub's metadata (``get_hf_file_metadata``: ETag, X-Repo-Commit, size,
the CDN location) first, then the bytes over plain HTTP (``huggingface_hub``'s ``http_get``, with
its progress bar) into ``blobs/<etag>.incomplete`` of the cache, appended with a Range request
when that file is already there; a run that is interrupted (Ctrl-C, a lost connection, a kill)
is continued by the next one. The finished file is checked against the hub's hash (sha256 for
LFS files) before it takes its final name ``blobs/<etag>``; ``hf_hub_download`` then adds the
snapshot link, so the cache is the one ``huggingface_hub`` itself writes and other tools find
the file there. huggingface_hub 2.x drops partial files on failure, hence this.

What the hub says never names a file of its own accord: ``huggingface_hub`` builds cache paths
from the ETag (``blobs/<etag>``, ``.locks/.../<etag>.lock``) and the commit
(``snapshots/<commit>/``) without checking them, so every metadata answer (``HEAD``) is checked
as it arrives (``hub_client``, an ``httpx`` response hook on the client ``huggingface_hub``
uses): the ETag it uses (``X-Linked-Etag``, else ``ETag``) must be a hub hash (40 or 64 hex
characters: a git blob sha1 or an LFS sha256) and ``X-Repo-Commit`` a 40-hex commit. Anything
else is refused in one line before a byte is written; every path written is also checked to
stay inside the hub cache folder.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

from tagmap.errors import InputError, TagmapError
from tagmap.models.checks import human_size, matches_hub_etag
from tagmap.models.specs import HubSource, sha256_file

# Bytes per write of the partial file: what an interruption can lose at most. huggingface_hub
# reads its DOWNLOAD_CHUNK_SIZE (10 MiB) at call time; it is set for the duration of one transfer.
CHUNK_BYTES = 1 << 20


HUB_HASH = re.compile(r"[0-9a-fA-F]{40}|[0-9a-fA-F]{64}")  # a git blob sha1 or an LFS sha256, as the hub names files
HUB_COMMIT = re.compile(r"[0-9a-fA-F]{40}")


class HubAnswerRefused(InputError):
    """The hub's metadata names something that is not a hub hash: nothing is written."""


def _normalised_etag(value: str) -> str:
    """An ETag header as ``huggingface_hub`` turns it into a name (``W/`` and quotes dropped)."""
    return value.strip().removeprefix("W/").strip('"')


def check_hub_metadata(headers, url: str) -> None:
    """Refuse a metadata answer whose ETag or commit could name a path (see the module docstring)."""
    etag = headers.get("x-linked-etag") or headers.get("etag")
    if etag is not None and not HUB_HASH.fullmatch(_normalised_etag(etag)):
        raise HubAnswerRefused(
            f"{url}: the hub's ETag {_normalised_etag(etag)[:80]!r} is not a hub hash (40 or 64 hex characters); "
            f"refused, nothing written: check HF_ENDPOINT ({endpoint()})"
        )
    commit = headers.get("x-repo-commit")
    if commit is not None and not HUB_COMMIT.fullmatch(commit.strip()):
        raise HubAnswerRefused(
            f"{url}: the hub's X-Repo-Commit {commit.strip()[:80]!r} is not a commit hash (40 hex characters); "
            f"refused, nothing written: check HF_ENDPOINT ({endpoint()})"
        )


def _check_response(response) -> None:
    if response.request.method == "HEAD":  # the metadata huggingface_hub names cache files after
        check_hub_metadata(response.headers, str(response.request.url))


_GUARDED = False


def hub_client() -> None:
    """Make ``huggingface_hub``'s shared HTTP client check every metadata answer (once per process)."""
    global _GUARDED
    if _GUARDED:
        return
    from huggingface_hub.utils import _http

    def factory():
        client = _http.default_client_factory()
        client.event_hooks["response"] = [*client.event_hooks.get("response", []), _check_response]
        return client

    _http.set_client_factory(factory)
    _GUARDED = True


def _inside(root: Path, path: Path) -> Path:
    """``path`` when it stays inside ``root`` (no ``..``, no absolute part), else refused."""
    resolved = Path(os.path.abspath(path))
    if not resolved.is_relative_to(Path(os.path.abspath(root))):
        raise HubAnswerRefused(f"{path}: outside the hub cache {root}; refused, nothing written")
    return path


@contextlib.contextmanager
def _chunk_size(n: int) -> Iterator[None]:
    from huggingface_hub import constants

    before = constants.DOWNLOAD_CHUNK_SIZE
    constants.DOWNLOAD_CHUNK_SIZE = n
    try:
        yield
    finally:
        constants.DOWNLOAD_CHUNK_SIZE = before


@dataclass
class Fetched:
    """Where a downloaded file is and what the hub said about it."""

    path: Path
    commit: str | None
    etag: str | None
    size: int
    resumed_from: int = 0  # bytes already there when this run started (0: fresh)
    transferred: int = 0  # bytes this run downloaded
    sha256: str | None = None
    from_cache: bool = False
    url: str | None = None
    hub_size: int | None = None  # the size the hub announced (None offline)


class DownloadInterrupted(TagmapError):
    """A download stopped by the user; the partial file is kept for the next run."""


def endpoint() -> str:
    from huggingface_hub import constants

    return constants.ENDPOINT


def cache_dir() -> Path:
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def offline() -> bool:
    from huggingface_hub import constants

    return bool(constants.is_offline_mode())


def _origin(url: str) -> tuple[str, str, int | None]:
    parsed = urlparse(url)
    return parsed.scheme, (parsed.hostname or "").lower(), parsed.port


def _hub_error(source: HubSource, filename: str, exc: BaseException, fix: str) -> TagmapError:
    """One line for anything huggingface_hub or the network raises."""
    from huggingface_hub import errors

    where = (
        f"{source.repo_type} repository {source.repo_id}, file {filename}, revision {source.revision} at {endpoint()}"
    )
    if isinstance(exc, errors.GatedRepoError):
        return InputError(
            f"{where}: the repository is gated: accept its terms on the hub and log in "
            f"(HF_TOKEN or `hf auth login`), then run again"
        )
    if isinstance(exc, errors.RepositoryNotFoundError):
        return InputError(f"{where}: repository not found (or private: set HF_TOKEN); {fix}")
    if isinstance(exc, errors.RevisionNotFoundError):
        return InputError(f"{where}: revision not found; {fix}")
    if isinstance(exc, (errors.OfflineModeIsEnabled, errors.LocalEntryNotFoundError)) and offline():
        return InputError(
            f"{where}: HF_HUB_OFFLINE is set and the file is not in the cache {cache_dir()}; "
            f"unset HF_HUB_OFFLINE to download, or {fix}"
        )
    if isinstance(exc, errors.LocalEntryNotFoundError):
        return TagmapError(
            f"{where}: the hub could not be reached and the file is not in the cache "
            f"{cache_dir()}; check the network, proxy or HF_ENDPOINT, or {fix}"
        )
    if isinstance(exc, errors.EntryNotFoundError):
        return InputError(f"{where}: file not found in the repository; {fix}")
    if isinstance(exc, errors.HfHubHTTPError):
        status = getattr(getattr(exc, "response", None), "status_code", "?")
        return TagmapError(
            f"{where}: the hub answered HTTP {status} ({str(exc).splitlines()[0]}); try again later, or {fix}"
        )
    return TagmapError(
        f"{where}: cannot download ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
        f"check the network, proxy or HF_ENDPOINT, then run again, or {fix}"
    )


def _hub_exceptions() -> tuple[type[BaseException], ...]:
    import httpx2
    from huggingface_hub import errors

    return (
        errors.HfHubHTTPError,
        errors.EntryNotFoundError,
        errors.OfflineModeIsEnabled,
        errors.FileMetadataError,
        httpx2.HTTPError,
        ConnectionError,
        TimeoutError,
    )


def fetch_small(source: HubSource, filename: str, fix: str) -> Fetched:
    """A small file of the repository through ``hf_hub_download`` (cache, offline mode, tokens)."""
    from huggingface_hub import hf_hub_download

    hub_client()
    try:
        local = hf_hub_download(source.repo_id, filename, repo_type=source.repo_type, revision=source.revision)
    except _hub_exceptions() as exc:
        raise _hub_error(source, filename, exc, fix) from None
    path = Path(local)
    return Fetched(
        path=path, commit=_commit_of_snapshot(path), etag=None, size=path.stat().st_size, from_cache=offline()
    )


def _commit_of_snapshot(path: Path) -> str | None:
    """The commit folder of ``.../snapshots/<commit>/<file>`` (None elsewhere)."""
    parts = path.parts
    if "snapshots" in parts:
        i = len(parts) - 1 - parts[::-1].index("snapshots")
        if i + 1 < len(parts):
            return parts[i + 1]
    return None


def _cached(source: HubSource, revision: str) -> Path | None:
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(source.repo_id, source.filename, revision=revision, repo_type=source.repo_type)
    return Path(found) if isinstance(found, str) else None


def partial_path(storage: Path, etag: str) -> Path:
    return storage / "blobs" / f"{etag}.incomplete"


def fetch_resumable(source: HubSource, fix: str, progress: bool = True) -> Fetched:
    """Download ``source`` into the huggingface_hub cache, continuing a partial file; checks the
    size and the hub's hash. Returns the snapshot path. See the module docstring."""
    from filelock import FileLock
    from huggingface_hub import get_hf_file_metadata, hf_hub_download, hf_hub_url
    from huggingface_hub.file_download import http_get, repo_folder_name
    from huggingface_hub.utils import build_hf_headers

    hub_client()
    if offline():
        try:
            path = Path(
                hf_hub_download(source.repo_id, source.filename, repo_type=source.repo_type, revision=source.revision)
            )
        except _hub_exceptions() as exc:
            raise _hub_error(source, source.filename, exc, fix) from None
        return Fetched(
            path=path,
            commit=_commit_of_snapshot(path),
            etag=_blob_name(path),
            size=path.stat().st_size,
            from_cache=True,
        )

    url = hf_hub_url(source.repo_id, source.filename, repo_type=source.repo_type, revision=source.revision)
    try:
        meta = get_hf_file_metadata(url)
    except _hub_exceptions() as exc:
        raise _hub_error(source, source.filename, exc, fix) from None
    if not meta.commit_hash or not meta.etag:
        raise TagmapError(
            f"{url}: the answer lacks X-Repo-Commit or ETag, so it is not a Hugging Face hub "
            f"endpoint; check HF_ENDPOINT ({endpoint()})"
        )
    etag, commit, size = meta.etag, meta.commit_hash, meta.size
    check_hub_metadata({"etag": etag, "x-repo-commit": commit}, url)  # also checked as it arrived
    cached = _cached(source, commit)
    if cached is not None:
        _write_ref(cached, source.revision, commit)
        return Fetched(
            path=cached, commit=commit, etag=etag, size=cached.stat().st_size, from_cache=True, url=url, hub_size=size
        )

    storage = cache_dir() / repo_folder_name(repo_id=source.repo_id, repo_type=source.repo_type)
    blob = _inside(cache_dir(), storage / "blobs" / etag)
    partial = _inside(cache_dir(), partial_path(storage, etag))
    partial.parent.mkdir(parents=True, exist_ok=True)
    resumed_from = transferred = 0
    digest = None
    # beside huggingface_hub's own locks
    lock = _inside(cache_dir(), cache_dir() / ".locks" / storage.name / f"{etag}.incomplete.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(lock)):
        if not blob.exists():
            have = partial.stat().st_size if partial.exists() else 0
            if size is not None and have > size:  # not a prefix of this file: start again
                partial.unlink()
                have = 0
            if size is not None:
                free = shutil.disk_usage(partial.parent).free
                if free < size - have:
                    raise InputError(
                        f"{partial.parent}: {human_size(free)} free but {human_size(size - have)} more "
                        f"are needed; free space there or set HF_HOME to a larger disk"
                    )
            resumed_from = have
            headers = build_hf_headers()
            location = meta.location or url
            if _origin(location) != _origin(url):
                headers.pop("authorization", None)  # a signed CDN address: the token stays on the hub
            try:
                with open(partial, "r+b" if have else "wb", buffering=0) as handle, _chunk_size(CHUNK_BYTES):
                    handle.seek(have)
                    http_get(
                        location,
                        handle,
                        resume_size=have,
                        headers=headers,
                        expected_size=size,
                        displayed_filename=source.filename,
                    )
            except KeyboardInterrupt:
                kept = partial.stat().st_size if partial.exists() else 0
                raise DownloadInterrupted(
                    f"interrupted: {size_pair_text(kept, size)} kept in {partial}; run the same command again to resume"
                ) from None
            except _hub_exceptions() + (OSError,) as exc:
                kept = partial.stat().st_size if partial.exists() else 0
                raise TagmapError(
                    f"{source.filename}: download stopped ({type(exc).__name__}: "
                    f"{str(exc).splitlines()[0] if str(exc) else ''}); "
                    f"{size_pair_text(kept, size)} kept in {partial}: run the same command again to resume"
                ) from None
            transferred = partial.stat().st_size - have
            digest = sha256_file(partial)
            if matches_hub_etag(partial, etag, digest) is not True:  # the ETag is a hub hash: always decidable
                partial.unlink()
                raise InputError(
                    f"{source.filename}: the downloaded file's hash ({digest[:12]}...) is not the hub's "
                    f"({etag[:12]}...): "
                    "the download was corrupted (partial file removed); run the same command again"
                )
            os.replace(partial, blob)
    # the snapshot link and the refs, written by huggingface_hub itself (the blob is there: no transfer)
    try:
        path = Path(hf_hub_download(source.repo_id, source.filename, repo_type=source.repo_type, revision=commit))
    except _hub_exceptions() as exc:
        raise _hub_error(source, source.filename, exc, fix) from None
    _write_ref(path, source.revision, commit)
    return Fetched(
        path=path,
        commit=commit,
        etag=etag,
        size=path.stat().st_size,
        resumed_from=resumed_from,
        transferred=transferred,
        sha256=digest,
        url=url,
        hub_size=size,
    )


def _blob_name(snapshot_file: Path) -> str | None:
    """The ``blobs/<etag>`` name a cache snapshot link points to (None without symlinks)."""
    target = Path(os.path.realpath(snapshot_file))
    return target.name if target != snapshot_file and target.parent.name == "blobs" else None


def size_pair_text(have: int, want: int | None) -> str:
    return f"{human_size(have, want)} of {human_size(want)}" if want else human_size(have)


def _write_ref(snapshot_file: Path, revision: str, commit: str) -> None:
    """``refs/<revision>`` = commit, as huggingface_hub writes it, so offline lookups of the
    branch name find the file."""
    if revision == commit:
        return
    parts = snapshot_file.parts
    if "snapshots" not in parts:
        return
    storage = Path(*parts[: len(parts) - 1 - parts[::-1].index("snapshots")])
    ref = storage / "refs" / revision
    try:
        if ref.is_file() and ref.read_text() == commit:
            return
        ref.parent.mkdir(parents=True, exist_ok=True)
        ref.write_text(commit)
    except OSError:
        pass  # a read-only cache: lookups by commit still work
