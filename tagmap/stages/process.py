"""Where a stage runs: in the driver's own process, or in a child process of its own.

SfM (pycolmap) and tagging (torch, with the tagger's activations) run in a child process each, so
that the driver (``tagmap.driver.build_map`` or a Luigi worker) stays small and torch, open3d and
pycolmap are never all resident in one process: each child holds the library its stage needs and
returns every byte to the system when it exits. open3d (the mesh, the depth stage's and the pose
graph's raycasts) stays in the driver: 140 MB of library, and the TSDF grid is freed (unmapped)
when the mesh is written; a child would start open3d up to three times (0.8 s each on a quiet
machine, several seconds on a busy one). The stage contract is
unchanged (``run(options, inputs, out_dir, context) -> Outputs``): the child gets the options,
the upstream outputs (paths) and the stage folder, runs the stage's ``run``, and sends its notes,
its progress and its summary back over a pipe; an error users can act on (``TagmapError``)
arrives as itself, any other error with the child's traceback.

Each stage module says where it runs: ``RUNS_IN_CHILD = True``, or a function
``runs_in_child(options, inputs)`` (SfM runs pycolmap, given poses do not); the environment
variable ``TAGMAP_STAGE_PROCESSES`` overrides it for every stage: ``inline`` (all in the
driver's process, e.g. under a debugger) or ``child`` (all in children).

Memory is measured here for every stage: the peak resident set of the process that ran it (the
child's own peak, or the driver's high-water mark reset at the stage's start) and the driver's
resident set beside it; ``tagmap.stages.runner.run_stage`` writes both into the build log.
"""

from __future__ import annotations

import base64
import json
import os
import pickle
import signal
import subprocess
import sys
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from tagmap.errors import TagmapError

ENV = "TAGMAP_STAGE_PROCESSES"
MODES = ("auto", "inline", "child")
_BOOT = "from tagmap.stages.process import child_main; child_main()"


@dataclass
class StageRun:
    """What running one stage gave: its summary, and where and in how much memory it ran."""

    summary: dict[str, Any]
    process: str  # "child" or "inline"
    peak_rss_mb: float | None  # peak resident set of the process that ran the stage
    driver_rss_mb: float | None  # the driver's resident set when the stage ended

    def log_fields(self) -> dict[str, Any]:
        fields: dict[str, Any] = {"process": self.process}
        if self.peak_rss_mb is not None:
            fields["peak_rss_mb"] = round(self.peak_rss_mb, 1)
        if self.driver_rss_mb is not None:
            fields["driver_rss_mb"] = round(self.driver_rss_mb, 1)
        return fields


def _status_mb(field: str) -> float | None:
    """A ``VmRSS`` / ``VmHWM`` figure of this process in MiB (Linux), else None."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Reset this process's resident high-water mark (Linux ``clear_refs`` 5); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_mb() -> float:
    """This process's peak resident set (MiB): ``VmHWM``, else ``ru_maxrss``."""
    hwm = _status_mb("VmHWM")
    if hwm is not None:
        return hwm
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def in_child(module: ModuleType, options: Any, inputs: Mapping[str, Any]) -> bool:
    """Whether the stage of ``module`` runs in a child process (``TAGMAP_STAGE_PROCESSES`` wins)."""
    mode = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise TagmapError(f"{ENV}={mode!r}: unknown; set it to one of {', '.join(MODES)} (or unset it)")
    if mode != "auto":
        return mode == "child"
    decide = getattr(module, "runs_in_child", None)
    return bool(decide(options, inputs) if callable(decide) else getattr(module, "RUNS_IN_CHILD", False))


def run_stage_function(
    stage: str, module: ModuleType, options: Any, inputs: Mapping[str, Any], out_dir: Path, context: Any
) -> StageRun:
    """Run ``module.run(options, inputs, out_dir, context)`` inline or in a child process."""
    if not in_child(module, options, inputs):
        resettable = _reset_peak()
        outputs = module.run(options, inputs, out_dir, context)
        return StageRun(dict(outputs.summary), "inline", _peak_mb() if resettable else None, _status_mb("VmRSS"))
    job = {
        "stage": stage,
        "options": options,
        "inputs": dict(inputs),
        "out_dir": Path(out_dir),
        "scene_dir": Path(context.scene_dir),
        "final_dir": Path(context.final_dir),
        "progress": context.progress is not None,
    }
    return _run_child(stage, job, context.note, context.progress)


def _tagmap_root() -> str | None:
    """The folder holding the running ``tagmap`` when a fresh interpreter would not find it there
    first (a checkout, another tree on ``sys.path``); None for an installed package."""
    import site

    import tagmap

    root = Path(tagmap.__file__).resolve().parents[1]
    installed = {Path(p).resolve() for p in [*site.getsitepackages(), site.getusersitepackages()]}
    return None if root in installed else str(root)


@dataclass
class _Child:
    """A started child: its process, the read end of its message pipe, who started it."""

    proc: subprocess.Popen
    read_fd: int
    owner: int  # the pid that started it (a forked Luigi worker must not use its parent's)


_WARM: dict[str, _Child] = {}


def _spawn(stage: str) -> _Child:
    """Start a child for ``stage``: it imports the stage (and its ``PREWARM`` modules), then waits
    for its job on stdin."""
    read_fd, write_fd = os.pipe()
    env = dict(os.environ)
    # the child imports the very tagmap this process runs (a checkout, a wheel, another tree)
    root = _tagmap_root()
    if root is not None:
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", _BOOT, str(write_fd), stage], stdin=subprocess.PIPE, pass_fds=(write_fd,), env=env
        )
    except BaseException:
        os.close(read_fd)
        os.close(write_fd)
        raise
    os.close(write_fd)
    return _Child(proc, read_fd, os.getpid())


def prewarm(stage: str) -> None:
    """Start ``stage``'s child now, so that its imports (torch for tagging: seconds) overlap the
    stages before it; the stage takes it when it runs. Idempotent; nothing when stages run inline.
    A child never used is killed when this process exits (or dies: it gets SIGTERM)."""
    if os.environ.get(ENV, "auto").strip().lower() == "inline":
        return
    warm = _WARM.get(stage)
    if warm is not None and warm.owner == os.getpid() and warm.proc.poll() is None:
        return
    if not _WARM:
        import atexit

        atexit.register(discard_prewarmed)
    _WARM[stage] = _spawn(stage)


def discard_prewarmed() -> None:
    """Kill the children this process prewarmed and did not use."""
    for stage, child in list(_WARM.items()):
        if child.owner != os.getpid():
            continue
        _WARM.pop(stage, None)
        child.proc.kill()
        child.proc.wait()
        os.close(child.read_fd)


def _take(stage: str) -> _Child:
    child = _WARM.pop(stage, None)
    if child is not None and child.owner == os.getpid() and child.proc.poll() is None:
        return child
    if child is not None and child.owner == os.getpid():
        os.close(child.read_fd)  # it died while it waited: start another
    return _spawn(stage)


def _run_child(stage: str, job: dict[str, Any], note: Callable[..., None], progress: Any) -> StageRun:
    child = _take(stage)
    proc, read_fd = child.proc, child.read_fd
    result: dict[str, Any] | None = None
    try:
        assert proc.stdin is not None
        try:
            proc.stdin.write(pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL))
            proc.stdin.close()
        except BrokenPipeError:  # the child died at start: its exit status says why, below
            pass
        with os.fdopen(read_fd, "r", encoding="utf-8") as messages:
            for line in messages:
                msg = json.loads(line)
                if "note" in msg:
                    note(msg["note"], **msg.get("fields", {}))
                elif "progress" in msg and progress is not None:
                    progress(*msg["progress"])
                elif "done" in msg or "error" in msg:
                    result = msg
        code = proc.wait()
    except BaseException:  # KeyboardInterrupt, a failing note callback ...: the child goes too
        proc.kill()
        proc.wait()
        raise
    if result is None:  # a stage that reported done is done, however its interpreter exits
        how = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
        hint = " (out of memory?)" if code == -signal.SIGKILL else ""
        raise TagmapError(f"the {stage} stage's process {how}{hint} before it finished; re-run the build")
    if "error" in result:
        raise _child_error(stage, result)
    return StageRun(result["done"], "child", result.get("peak_rss_mb"), _status_mb("VmRSS"))


def _child_error(stage: str, result: Mapping[str, Any]) -> BaseException:
    try:
        exc = pickle.loads(base64.b64decode(result["error"]))
    except Exception:  # noqa: BLE001 - an exception that does not unpickle: its text stands in
        exc = None
    if isinstance(exc, TagmapError):
        return exc
    if result.get("tagmap_error"):
        return TagmapError(result.get("text", f"the {stage} stage failed"))
    return RuntimeError(f"the {stage} stage failed in its process:\n{result.get('traceback', '')}".rstrip())


# --- the child ------------------------------------------------------------------------------------
def _die_with_parent() -> None:
    """Linux: this process gets SIGTERM when the driver dies (a killed Luigi worker)."""
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6").prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def child_main() -> None:
    """Entry point of a stage's child process: read the job from stdin, run the stage, report."""
    _die_with_parent()
    parent = os.getppid()
    out = os.fdopen(int(sys.argv[1]), "w", encoding="utf-8", buffering=1)

    def send(msg: Mapping[str, Any]) -> None:
        out.write(json.dumps(msg, default=str) + "\n")
        out.flush()

    try:
        from tagmap.stages import StageContext, stage_module

        if len(sys.argv) > 2:  # import the stage's heavy modules before the job comes (prewarm)
            import importlib

            for name in getattr(stage_module(sys.argv[2]), "PREWARM", ()):
                importlib.import_module(name)
        job = pickle.load(sys.stdin.buffer)
        if os.getppid() != parent:  # the driver died while this process started
            return

        def note(message: str, **fields: Any) -> None:
            send({"note": message, "fields": fields})

        def progress(done: int, total: int, message: str) -> None:
            send({"progress": [done, total, message]})

        context = StageContext(job["scene_dir"], job["final_dir"], note, progress if job["progress"] else None)
        outputs = stage_module(job["stage"]).run(job["options"], job["inputs"], job["out_dir"], context)
        send({"done": dict(outputs.summary), "peak_rss_mb": _peak_mb()})
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the driver
        try:
            blob = base64.b64encode(pickle.dumps(exc)).decode()
        except Exception:  # noqa: BLE001
            blob = ""
        send(
            {
                "error": blob,
                "tagmap_error": isinstance(exc, TagmapError),
                "text": str(exc),
                "traceback": traceback.format_exc(),
            }
        )
    finally:
        out.close()
