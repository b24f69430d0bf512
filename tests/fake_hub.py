"""A Hugging Face hub played on 127.0.0.1 for the `tagmap models` tests.

Two HTTP servers on loopback ports, speaking what ``huggingface_hub`` reads:

- the hub (``HF_ENDPOINT``): ``HEAD``/``GET /{repo_id}/resolve/{revision}/{file}`` (``/spaces/...``
  and ``/datasets/...`` for those repository types). Small files answer 200 with ``ETag`` (the git
  blob sha1), ``X-Repo-Commit`` and ``Content-Length``; LFS files (``.pth``) answer 302 to the
  CDN with ``X-Linked-Etag`` (sha256), ``X-Linked-Size`` and ``X-Repo-Commit``, as the real hub
  does. Unknown repositories, revisions and files answer 404 with ``X-Error-Code``
  (``RepoNotFound``, ``RevisionNotFound``, ``EntryNotFound``).
- the CDN (another origin): ``GET /blobs/{sha256}`` with ``Content-Length``, ``Accept-Ranges``,
  ``Range: bytes=N-`` answered 206 with ``Content-Range``. Faults for the tests: stall after N
  bytes until released (a download to interrupt), drop the connection after N bytes once (a
  lost connection), or serve other bytes than the hash the hub announces (corruption).

Every request is logged (server, method, path, headers) so the tests can assert what the client
did: the Range it sent, that its token reached the hub but not the CDN.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


def git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass
class Repo:
    repo_id: str
    repo_type: str
    commit: str
    files: dict[str, bytes]
    lfs: set[str]
    announced_sha256: dict[str, str] = field(default_factory=dict)  # overrides, to serve corruption
    announced_etag: dict[str, str] = field(default_factory=dict)  # overrides of a small file's ETag
    announced_commit: str | None = None  # overrides X-Repo-Commit (a hostile hub)


@dataclass
class Logged:
    server: str
    method: str
    path: str
    headers: dict[str, str]
    status: int = 0
    sent: int = 0


class FakeHub:
    def __init__(self) -> None:
        self.repos: dict[tuple[str, str], Repo] = {}
        self.blobs: dict[str, bytes] = {}
        self.log: list[Logged] = []
        self.stall_after: dict[str, int] = {}  # sha256 -> bytes sent before stalling (every request)
        self.drop_after: dict[str, int] = {}  # sha256 -> bytes sent before closing (once)
        self.release = threading.Event()
        self.required_token: str | None = None
        self._lock = threading.Lock()
        self.hub = ThreadingHTTPServer(("127.0.0.1", 0), self._handler("hub"))
        self.cdn = ThreadingHTTPServer(("127.0.0.1", 0), self._handler("cdn"))
        self.hub.daemon_threads = self.cdn.daemon_threads = True
        self._threads = [threading.Thread(target=s.serve_forever, daemon=True) for s in (self.hub, self.cdn)]

    # ----------------------------------------------------------------- setup
    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.hub.server_address[1]}"

    @property
    def cdn_url(self) -> str:
        return f"http://127.0.0.1:{self.cdn.server_address[1]}"

    def add_repo(
        self,
        repo_id: str,
        files: dict[str, bytes | Path],
        repo_type: str = "model",
        lfs_suffixes: tuple[str, ...] = (".pth",),
    ) -> Repo:
        data = {name: (Path(v).read_bytes() if isinstance(v, Path) else v) for name, v in files.items()}
        commit = hashlib.sha1(
            repr(sorted((k, hashlib.sha256(v).hexdigest()) for k, v in data.items())).encode()
        ).hexdigest()
        repo = Repo(repo_id, repo_type, commit, data, {n for n in data if n.endswith(lfs_suffixes)})
        for name in repo.lfs:
            self.blobs[hashlib.sha256(data[name]).hexdigest()] = data[name]
        self.repos[(repo_type, repo_id)] = repo
        return repo

    def start(self) -> FakeHub:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self.release.set()
        for server in (self.hub, self.cdn):
            server.shutdown()
            server.server_close()

    def requests(self, server: str, method: str | None = None) -> list[Logged]:
        with self._lock:
            return [r for r in self.log if r.server == server and (method is None or r.method == method)]

    # ----------------------------------------------------------------- serving
    def _handler(self, role: str):
        hub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:  # quiet
                pass

            def _entry(self) -> Logged:
                entry = Logged(role, self.command, self.path, {k.lower(): v for k, v in self.headers.items()})
                with hub._lock:
                    hub.log.append(entry)
                return entry

            def do_HEAD(self) -> None:
                self._serve(body=False)

            def do_GET(self) -> None:
                self._serve(body=True)

            def _send(
                self, entry: Logged, status: int, headers: dict[str, str], body: bytes = b"", send_body: bool = True
            ) -> None:
                entry.status = status
                self.send_response(status)
                for k, v in headers.items():
                    self.send_header(k, v)
                if "Content-Length" not in headers:
                    self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if send_body and body:
                    self.wfile.write(body)
                    entry.sent = len(body)

            def _error(self, entry: Logged, status: int, code: str, message: str, commit: str | None = None) -> None:
                headers = {"X-Error-Code": code, "X-Error-Message": message, "Content-Type": "text/plain"}
                if commit:
                    headers["X-Repo-Commit"] = commit
                self._send(entry, status, headers, message.encode(), self.command == "GET")

            def _serve(self, body: bool) -> None:
                entry = self._entry()
                if role == "hub":
                    self._serve_hub(entry, body)
                else:
                    self._serve_cdn(entry, body)

            def _serve_hub(self, entry: Logged, body: bool) -> None:
                path = self.path.split("?", 1)[0]
                parts = path.strip("/").split("/")
                repo_type = "model"
                if parts and parts[0] in ("spaces", "datasets"):
                    repo_type = {"spaces": "space", "datasets": "dataset"}[parts.pop(0)]
                if len(parts) < 5 or parts[2] != "resolve":
                    return self._error(entry, 404, "RepoNotFound", "not a resolve address")
                repo_id, revision, filename = f"{parts[0]}/{parts[1]}", parts[3], "/".join(parts[4:])
                repo = hub.repos.get((repo_type, repo_id))
                if hub.required_token and self.headers.get("Authorization") != f"Bearer {hub.required_token}":
                    return self._error(entry, 401, "RepoNotFound", "Repository not found (or no access)")
                if repo is None:
                    return self._error(entry, 404, "RepoNotFound", "Repository not found")
                if revision not in ("main", repo.commit):
                    return self._error(entry, 404, "RevisionNotFound", f"Invalid rev id: {revision}")
                if filename not in repo.files:
                    return self._error(entry, 404, "EntryNotFound", f"{filename} does not exist", repo.commit)
                data = repo.files[filename]
                commit = repo.announced_commit or repo.commit
                if filename in repo.lfs:
                    sha = repo.announced_sha256.get(filename, hashlib.sha256(data).hexdigest())
                    real = hashlib.sha256(data).hexdigest()
                    headers = {
                        "Location": f"{hub.cdn_url}/blobs/{real}?X-Amz-Signature=test",
                        "X-Repo-Commit": commit,
                        "X-Linked-Etag": f'"{sha}"',
                        "X-Linked-Size": str(len(data)),
                        "ETag": f'"{git_blob_sha1(b"pointer " + sha.encode())}"',
                        "Accept-Ranges": "bytes",
                    }
                    return self._send(entry, 302, headers, b"", False)
                headers = {
                    "ETag": f'"{repo.announced_etag.get(filename, git_blob_sha1(data))}"',
                    "X-Repo-Commit": commit,
                    "Content-Type": "application/octet-stream",
                    "Accept-Ranges": "bytes",
                }
                self._send(entry, 200, headers, data, body)

            def _serve_cdn(self, entry: Logged, body: bool) -> None:
                sha = self.path.split("?", 1)[0].rsplit("/", 1)[-1]
                data = hub.blobs.get(sha)
                if data is None:
                    return self._send(entry, 404, {"Content-Type": "text/plain"}, b"no such blob", body)
                start = 0
                status = 200
                rng = self.headers.get("Range")
                headers = {"ETag": f'"{sha}"', "Accept-Ranges": "bytes", "Content-Type": "application/octet-stream"}
                if rng:
                    start = int(rng.removeprefix("bytes=").split("-")[0])
                    if start >= len(data):
                        return self._send(entry, 416, {"Content-Range": f"bytes */{len(data)}"}, b"", False)
                    status = 206
                    headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
                payload = data[start:]
                headers["Content-Length"] = str(len(payload))
                entry.status = status
                self.send_response(status)
                for k, v in headers.items():
                    self.send_header(k, v)
                self.end_headers()
                if not body:
                    return
                stall = hub.stall_after.get(sha)
                with hub._lock:
                    drop = hub.drop_after.pop(sha, None)
                limit = drop if drop is not None else stall
                sent = 0
                try:
                    if limit is not None and start < limit:
                        first = payload[: limit - start]
                        self.wfile.write(first)
                        self.wfile.flush()
                        sent = len(first)
                        if drop is not None:
                            entry.sent = sent
                            self.close_connection = True
                            return
                        hub.release.wait(60)
                    for i in range(sent, len(payload), 1 << 16):
                        self.wfile.write(payload[i : i + (1 << 16)])
                        sent = i + len(payload[i : i + (1 << 16)])
                except (BrokenPipeError, ConnectionResetError):
                    pass
                entry.sent = sent

        return Handler
