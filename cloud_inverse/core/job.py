"""A background job: one worker thread running a pure-core callable, a queue back to
the caller's (main) thread, and a cancel event.

The worker NEVER touches bpy: it gets plain inputs (core Scene, arrays, settings) and
returns plain results. Progress and the result travel through a queue that only
:meth:`Job.poll`, called on the main thread, drains; so Blender's data is read and
written on the main thread only. The UI path (a modal operator's timer) and the
headless path (:meth:`Job.pump`, a blocking loop in ``execute``) both call ``poll``:
one code path.

The callable receives ``progress(fraction, stage)`` and ``cancel() -> bool``, and a
third argument ``publish(result)`` when it takes three: a partial result (the first
candidates of a quick pass) that poll() hands to the main thread as ``partial``; core
functions (precompute, pipeline.estimate) check ``cancel`` often and raise
``errors.Cancelled``, so a cancel request ends the worker within a fraction of a
second. ``progress`` also raises Cancelled when cancel was requested, so any
callable that reports progress is cancellable even if it never asks.
"""
from __future__ import annotations

import inspect
import queue
import threading
import time
import traceback
from typing import Any, Callable

from .errors import Cancelled, CloudInverseError

#: job states
RUNNING, DONE, FAILED, CANCELLED = "RUNNING", "DONE", "FAILED", "CANCELLED"


class Job:
    """Run ``fn(progress, cancel)`` in a worker thread.

    After :meth:`start`, call :meth:`poll` on the main thread (it never blocks): it
    drains the queue, updates ``fraction``/``stage``/``state`` and returns True once the
    job has finished (``state`` in DONE, FAILED, CANCELLED). ``result`` holds the
    return value after DONE, ``error`` the message after FAILED/CANCELLED; ``partial``
    the last result the worker published (``partials`` counts them), which the caller
    may show until the job ends. ``on_progress(fraction, stage)`` (optional) is called
    from poll, on the main thread.
    """

    def __init__(self, fn: Callable[[Callable, Callable], Any], name: str = "job",
                 on_progress: Callable[[float, str], None] | None = None):
        self.fn = fn
        self.name = name
        self.on_progress = on_progress
        self.fraction = 0.0
        self.stage = "queued"
        self.state = RUNNING
        self.result = None
        self.partial = None
        self.partials = 0
        self.error: str | None = None
        self.traceback: str | None = None
        self._queue: queue.Queue = queue.Queue()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.started_at = None
        self.finished_at = None

    # -- worker side (other thread) --------------------------------------------------
    def _progress(self, fraction: float, stage: str = "") -> None:
        self._queue.put(("progress", float(fraction), str(stage)))
        if self._cancel.is_set():
            raise Cancelled(f"{self.name} cancelled")

    def _cancelled(self) -> bool:
        return self._cancel.is_set()

    def _publish(self, result) -> None:
        self._queue.put(("partial", result, None))
        if self._cancel.is_set():
            raise Cancelled(f"{self.name} cancelled")

    def _run(self) -> None:
        try:
            try:
                takes = len(inspect.signature(self.fn).parameters)
            except (TypeError, ValueError):
                takes = 2
            args = (self._progress, self._cancelled) + ((self._publish,) if takes >= 3 else ())
            out = self.fn(*args)
        except Cancelled as e:
            self._queue.put(("cancelled", str(e) or f"{self.name} cancelled", None))
        except CloudInverseError as e:
            self._queue.put(("failed", str(e), None))
        except Exception as e:  # a bug: keep the traceback for the console
            self._queue.put(("failed", f"{self.name} failed: {type(e).__name__}: {e}", traceback.format_exc()))
        else:
            if self._cancel.is_set():
                self._queue.put(("cancelled", f"{self.name} cancelled", None))
            else:
                self._queue.put(("done", out, None))

    # -- main-thread side -------------------------------------------------------------
    def start(self) -> "Job":
        self.started_at = time.perf_counter()
        self.stage = "starting"
        self._thread = threading.Thread(target=self._run, name=f"cloud_inverse:{self.name}", daemon=True)
        self._thread.start()
        return self

    def cancel(self) -> None:
        """Ask the worker to stop; poll() reports CANCELLED once it has."""
        self._cancel.set()

    @property
    def finished(self) -> bool:
        return self.state != RUNNING

    def poll(self) -> bool:
        """Drain the queue (non-blocking); True when the job has finished. Only what is
        queued on entry: a worker reporting progress faster than this drains it would
        otherwise keep it here for ever (the rest waits for the next poll)."""
        for _ in range(max(1, self._queue.qsize())):
            try:
                kind, a, b = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == "progress":
                self.fraction, self.stage = a, b
                if self.on_progress is not None:
                    self.on_progress(a, b)
            elif kind == "partial":
                self.partial, self.partials = a, self.partials + 1
            elif kind == "done":
                self.result, self.state, self.fraction, self.stage = a, DONE, 1.0, "done"
            elif kind == "cancelled":
                self.error, self.state, self.stage = a, CANCELLED, "cancelled"
            else:
                self.error, self.traceback, self.state, self.stage = a, b, FAILED, "failed"
        if self.finished and self.finished_at is None:
            self.finished_at = time.perf_counter()
            if self._thread is not None:
                self._thread.join(timeout=1.0)
        return self.finished

    def pump(self, interval: float = 0.05, timeout: float | None = None,
             should_cancel: Callable[[], bool] | None = None) -> str:
        """Block, polling every ``interval`` s, until the job finishes (headless path).

        should_cancel() → True cancels the job (e.g. a test's cancel request);
        timeout (s) cancels it too. Returns the final state.
        """
        t0 = time.perf_counter()
        while not self.poll():
            if should_cancel is not None and should_cancel():
                self.cancel()
            if timeout is not None and time.perf_counter() - t0 > timeout:
                self.cancel()
            time.sleep(interval)
        return self.state

    def wait_result(self, **kw):
        """pump(), then the result; raises CloudInverseError / Cancelled otherwise."""
        state = self.pump(**kw)
        if state == DONE:
            return self.result
        if state == CANCELLED:
            raise Cancelled(self.error or f"{self.name} cancelled")
        raise CloudInverseError(self.error or f"{self.name} failed")
