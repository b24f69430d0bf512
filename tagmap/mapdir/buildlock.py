"""The build lock of a map directory OUT: which builds are running into it (``OUT/build.lock``).

A build registers itself before it writes into OUT (``acquire``): its run hash (the build's
identity), the process that owns it (``pid@host`` and the process's start time, so a reused pid is
not mistaken for it) and its scheduler. A second build is refused with one line naming the
running one (:class:`BuildLockedError`) when

- it builds another configuration (another run hash): two builds must not replace each other's map;
- it builds the same configuration without a shared central scheduler: a second copy of the same
  command would only repeat the work, and must not report success before the map exists.

Workers of one luigid scheduler building the same configuration share the lock: the scheduler
runs each task once, and whichever worker publishes releases it. A registration whose process
is dead (same host) is ignored; one of another host is assumed alive until ``tagmap clean OUT
--unlock`` removes it. Publishing marks the lock ``publishing`` so readers wait a moment instead
of refusing a map that is being replaced.

The file is read and rewritten under an exclusive ``flock``, so registrations never race.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.mapdir.atomic import pid_alive

LOCK_FILE = "build.lock"
LOCAL = "local"


class BuildLockedError(InputError):
    """Another build is running into the same OUT."""


def _process_start(pid: int) -> str | None:
    """The start time of a process (Linux ``/proc/<pid>/stat`` field 22), to tell reused pids apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


@dataclass(frozen=True)
class Owner:
    """Who holds a registration: a process and the scheduler it works for (``local`` or a luigid URL)."""

    pid: int
    host: str
    scheduler: str = LOCAL
    started: str | None = None

    @classmethod
    def this_process(cls, scheduler: str = LOCAL, pid: int | None = None) -> Owner:
        pid = os.getpid() if pid is None else int(pid)
        return cls(pid, socket.gethostname(), scheduler, _process_start(pid))

    def same_process(self, other: Owner) -> bool:
        return (self.pid, self.host) == (other.pid, other.host)

    def alive(self) -> bool:
        if self.host != socket.gethostname():
            return True  # cannot tell: assumed running until `tagmap clean OUT --unlock`
        if not pid_alive(self.pid):
            return False
        return self.started is None or _process_start(self.pid) in (None, self.started)

    def describe(self) -> str:
        return f"pid {self.pid}@{self.host}"


@dataclass
class Registration:
    run: str
    owner: Owner
    since_utc: str
    state: str = "building"  # or "publishing"
    command: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "owner": asdict(self.owner)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Registration:
        o = d.get("owner") or {}
        owner = Owner(int(o["pid"]), str(o["host"]), str(o.get("scheduler", LOCAL)), o.get("started"))
        return cls(str(d["run"]), owner, str(d.get("since_utc", "")), str(d.get("state", "building")),
                   str(d.get("command", "")), dict(d.get("extra") or {}))  # fmt: skip


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@contextlib.contextmanager
def _locked(out_dir: str | os.PathLike, create: bool = True) -> Iterator[list[Registration]]:
    """The registrations of OUT under an exclusive flock; changes to the list are written back."""
    path = Path(out_dir) / LOCK_FILE
    if not create and not path.exists():
        yield []
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover (not POSIX): registrations without the flock
            pass
        raw = b""
        while chunk := os.read(fd, 1 << 16):
            raw += chunk
        regs: list[Registration] = []
        try:
            doc = json.loads(raw) if raw.strip() else {}
            regs = [Registration.from_json(r) for r in doc.get("builds", [])]
        except (ValueError, KeyError, TypeError, AttributeError):
            regs = []  # a torn or foreign file: start over (the flock makes writes whole)
        before = [r.to_json() for r in regs]
        yield regs
        after = [r.to_json() for r in regs]
        if after != before:
            data = (json.dumps({"builds": after}, indent=1) + "\n").encode() if after else b""
            os.lseek(fd, 0, os.SEEK_SET)
            os.ftruncate(fd, 0)
            os.write(fd, data)
            os.fsync(fd)
    finally:
        os.close(fd)  # releases the flock


def _conflict(out: Path, mine: Owner, run: str, other: Registration) -> str | None:
    if other.owner.same_process(mine):
        return None
    who = f"{other.owner.describe()}, since {other.since_utc}"
    if other.run != run:
        return (
            f"{out}: another build with other parameters is running into this out directory ({who}, build "
            f"{other.run}); wait for it to finish or stop it, or choose another --out-dir"
        )
    if mine.scheduler == LOCAL or other.owner.scheduler != mine.scheduler:
        return (
            f"{out}: this build is already running ({who}); wait for it to finish (the map is ready when it "
            "exits 0), or stop it and run again"
        )
    return None  # workers of one central scheduler: it runs every task once


def acquire(out_dir: str | os.PathLike, run: str, owner: Owner | None = None, command: str = "") -> None:
    """Register build ``run`` of ``owner`` in OUT, or raise :class:`BuildLockedError` naming the build
    that is running there (see the module docstring). Idempotent for the same process."""
    out = Path(out_dir)
    owner = owner or Owner.this_process()
    with _locked(out) as regs:
        regs[:] = [r for r in regs if r.owner.alive()]
        for other in regs:
            problem = _conflict(out, owner, run, other)
            if problem:
                raise BuildLockedError(problem)
        if not any(r.owner.same_process(owner) and r.run == run for r in regs):
            cmd = command or " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:300]
            regs.append(Registration(run, owner, _utc_now(), command=cmd))


def release(out_dir: str | os.PathLike, run: str | None = None, owner: Owner | None = None) -> None:
    """Remove registrations: of build ``run`` (every cooperating worker's), or of ``owner``'s process."""
    out = Path(out_dir)
    if not (out / LOCK_FILE).exists():
        return
    with contextlib.suppress(OSError), _locked(out, create=False) as regs:
        keep = []
        for r in regs:
            if run is not None and r.run == run:
                continue
            if owner is not None and r.owner.same_process(owner):
                continue
            keep.append(r)
        regs[:] = keep


def set_state(out_dir: str | os.PathLike, run: str, state: str) -> None:
    with _locked(out_dir) as regs:
        for r in regs:
            if r.run == run:
                r.state = state


def holders(out_dir: str | os.PathLike) -> list[Registration]:
    """The registrations of OUT whose process is (or may be) alive."""
    out = Path(out_dir)
    if not (out / LOCK_FILE).is_file():
        return []
    try:
        doc = json.loads((out / LOCK_FILE).read_text() or "{}")
        regs = [Registration.from_json(r) for r in doc.get("builds", [])]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return []
    return [r for r in regs if r.owner.alive()]


def publishing(out_dir: str | os.PathLike) -> bool:
    return any(r.state == "publishing" for r in holders(out_dir))


def clear(out_dir: str | os.PathLike, other_hosts: bool = False) -> list[Registration]:
    """Remove registrations of dead processes (and, with ``other_hosts``, every other host's);
    returns what was removed."""
    out = Path(out_dir)
    removed: list[Registration] = []
    if not (out / LOCK_FILE).exists():
        return removed
    here = socket.gethostname()
    with _locked(out, create=False) as regs:
        keep: list[Registration] = []
        for r in regs:
            dead = not r.owner.alive() or (other_hosts and r.owner.host != here)
            (removed if dead else keep).append(r)
        regs[:] = keep
    return removed


_EXIT_HOOKS: set[str] = set()


def release_at_exit(out_dir: str | os.PathLike, owner: Owner) -> None:
    """Remove ``owner``'s registrations in OUT when this process exits normally (a kill leaves them
    to the liveness check)."""
    import atexit

    key = f"{Path(out_dir).resolve()}|{owner.pid}"
    if key in _EXIT_HOOKS or owner.pid != os.getpid():
        return
    _EXIT_HOOKS.add(key)
    atexit.register(release, str(out_dir), None, owner)
