"""How failures reach the user: one ``tagmap: error: <message>`` line per failed task, Luigi's
log without the traceback of errors users can act on, and ``build-status.json`` = failed."""

from __future__ import annotations

import logging
import sys

import luigi

from tagmap.errors import InputError, TagmapError
from tagmap.mapdir import buildlock, workspace

logger = logging.getLogger("luigi-interface")


class _OneLineTagmapErrors(logging.Filter):
    """Drop the traceback of TagmapError failures from Luigi's log: the message says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, TagmapError):
            record.msg = f"{record.getMessage()}: {exc}"
            record.args = ()
            record.exc_info = None
            record.exc_text = None
        return True


def install_error_reporting() -> None:
    """Print ``tagmap: error: <message>`` once per failed task and keep Luigi's log short."""
    if getattr(install_error_reporting, "_done", False):
        return
    install_error_reporting._done = True  # type: ignore[attr-defined]
    logger.addFilter(_OneLineTagmapErrors())

    @luigi.Task.event_handler(luigi.Event.FAILURE)
    def _report(task: luigi.Task, exception: BaseException) -> None:
        if isinstance(exception, TagmapError):
            print(f"tagmap: error: {exception}", file=sys.stderr, flush=True)
        out_dir = getattr(task, "out_dir", None)
        scene_dir = getattr(task, "scene_dir", None)
        if out_dir and scene_dir and not isinstance(exception, buildlock.BuildLockedError):
            workspace.record_failure(out_dir, scene_dir, exception)  # (a running build's OUT is not ours)
        if out_dir and hasattr(task, "lock_owner"):
            buildlock.release(out_dir, owner=task.lock_owner())


class ReportError(luigi.Task):
    """Stands in for tasks that could not be scheduled (e.g. ``BuildTagMaps`` without scenes): it
    fails with the message, so the error is one line and the exit non-zero, like any failure."""

    task_namespace = "tagmap"
    message = luigi.Parameter()
    # the scene it stands for, if any: its OUT then records the failure like any failed stage
    scene_dir = luigi.OptionalStrParameter(default=None)
    out_dir = luigi.OptionalStrParameter(default=None)

    def complete(self) -> bool:
        return False

    def run(self) -> None:
        raise InputError(self.message)

    def on_failure(self, exception: BaseException) -> str:
        return f"{type(exception).__name__}: {exception}"
