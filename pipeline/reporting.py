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


LOG_LINE_CHARS = 300  # a task as Luigi's log lines print it: at most this long (issue 19)
_PATH_CHARS = 60  # a scene or OUT path longer than this shows its end


def _shorten(text: str, limit: int = _PATH_CHARS) -> str:
    return text if len(text) <= limit else "..." + text[-(limit - 3) :]


def short_task_str(task: luigi.Task, stages: tuple[str, ...]) -> str:
    """How a task prints in Luigi's log (``[pid ...] Worker ... running   <task>``): its family,
    its folders, the significant options of ``stages`` that differ from their defaults, and the
    hash of its task id, in at most ``LOG_LINE_CHARS`` characters, e.g.
    ``tagmap.Tagging(scene_dir=flat, out_dir=out, tagger=labels; id 3f2a9c01d4)``.

    Only the printing changes: the task id (and so which task is which) is Luigi's, built from
    every significant parameter as before."""
    from tagmap.stages.options import STAGE_OPTIONS

    params = dict(task.get_params())
    head = [
        f"{name}={_shorten(str(getattr(task, name)))}"
        for name in ("scene_dir", "out_dir", "scenes_file", "scenes_glob", "out_root")
        if name in params and getattr(task, name, None) not in (None, "")
    ]
    changed: list[str] = []
    for stage in stages:
        for f in STAGE_OPTIONS[stage].option_fields():
            if not f.significant or f.name not in params:
                continue
            value = getattr(task, f.name)
            try:
                same = f.coerce(value) == f.default
            except (TagmapError, TypeError, ValueError):
                same = False  # a bad value: show it (the task reports it when it runs)
            text = f"{f.name}={_shorten(params[f.name].serialize(value), 40)}"
            if not same and text not in changed:
                changed.append(text)
    tail = f"; id {task.task_id.rsplit('_', 1)[-1]})"
    family = task.get_task_family()
    shown = list(changed)
    while True:
        more = len(changed) - len(shown)
        parts = [*head, *shown] + ([f"+{more} more"] if more else [])
        line = f"{family}({', '.join(parts)}{tail}"
        if len(line) <= LOG_LINE_CHARS or not shown:
            return line
        shown.pop()
