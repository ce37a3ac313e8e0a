"""Read a recording ahead of the fusion step: a worker (a forked process by default, or a thread) iterates the
recording's frames while the caller fuses the earlier ones, so that parsing files costs the replay no wall time when a
second core is free.

The frames come out in order through a bounded queue (at most `depth` frames wait: memory stays flat however
long the recording); an error in the worker is raised in the caller at the frame it happened, as the same
exception (its message names the file). The worker's own reading time is summed in `reading_s`, the caller's
time blocked on the queue in `waiting_s`, so a replay can say what reading costs and how much of it is hidden.

A forked worker inherits the iterator (no pickling of it, and the calibration, layout and file lists are already
there); its frames are pickled through the queue, which costs far less than parsing them.
"""
import multiprocessing
import pickle
import queue
import signal
import threading
import time
from typing import Generic, Iterable, Iterator, Optional, Tuple, TypeVar

T = TypeVar("T")
KINDS = ("process", "thread", "inline")
_END = object()
_POLL_S = 0.5   # how often a caller blocked on the queue checks that the worker is still alive


def _portable(exc: BaseException) -> BaseException:
    """`exc` if it survives pickling (the process queue's way), else a RuntimeError with its type and text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:   # noqa: BLE001 - any failure to pickle means: send the text instead
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _ended(k: int, count: int) -> RuntimeError:
    return RuntimeError(f"reader: the recording ended after {k} of the {count} frames it was said to have")


def _work(frames: Iterable[T], count: int, out, stop) -> None:
    """Worker loop: (k, frame, None, seconds) per frame, or (k, None, error, 0) and stop."""
    source = iter(frames)
    for k in range(count):
        if stop.is_set():
            return
        start = time.perf_counter()
        try:
            frame = next(source)
        except StopIteration:
            out.put((k, None, _ended(k, count), 0.0))
            return
        except Exception as exc:   # noqa: BLE001 - every error goes to the caller, who raises it
            out.put((k, None, _portable(exc), 0.0))
            return
        out.put((k, frame, None, time.perf_counter() - start))


def _work_in_process(frames: Iterable[T], count: int, out, stop) -> None:
    """`_work` in the forked process, deaf to Ctrl-C (the caller gets it, and stops the worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _work(frames, count, out, stop)


class ReadAhead(Generic[T]):
    """The first `count` items of `frames` in order, iterated by a worker of `kind` ("process", "thread", or
    "inline": in the caller, for comparison) up to `depth` frames ahead. Iterate once; `close` (or the `with`
    block's end) stops the worker early."""

    def __init__(self, frames: Iterable[T], count: int, *, kind: str = "process", depth: int = 16):
        if kind not in KINDS:
            raise ValueError(f"reader kind {kind!r}: use one of {', '.join(KINDS)}")
        if depth < 1:
            raise ValueError(f"read-ahead depth {depth!r}: give at least one frame")
        self.frames, self.count, self.kind = frames, count, kind
        self.reading_s = self.waiting_s = 0.0
        self._worker = None
        if kind == "process":
            context = multiprocessing.get_context("fork")
            self._queue, self._stop = context.Queue(depth), context.Event()
            self._worker = context.Process(target=_work_in_process, args=(frames, count, self._queue, self._stop),
                                           name="edgepose-reader", daemon=True)
        elif kind == "thread":
            self._queue, self._stop = queue.Queue(depth), threading.Event()
            self._worker = threading.Thread(target=_work, args=(frames, count, self._queue, self._stop),
                                            name="edgepose-reader", daemon=True)
        if self._worker is not None:
            self._worker.start()

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[T]:
        if self.kind != "inline" and self._worker is None:
            raise RuntimeError("reader: closed, or iterated twice: make a new ReadAhead")
        source = iter(self.frames)
        for k in range(self.count):
            if self.kind == "inline":
                start = time.perf_counter()
                frame = next(source, _END)
                if frame is _END:
                    raise _ended(k, self.count)
                self.reading_s += time.perf_counter() - start
                yield frame
                continue
            start = time.perf_counter()
            index, frame, error, seconds = self._next(k)
            self.waiting_s += time.perf_counter() - start
            self.reading_s += seconds
            if error is not None:
                self.close()
                raise error
            if index != k:
                raise RuntimeError(f"reader: frame {index} came when frame {k} was due")
            yield frame

    def _next(self, k: int) -> Tuple[int, Optional[T], Optional[BaseException], float]:
        while True:
            try:
                return self._queue.get(timeout=_POLL_S)
            except queue.Empty:
                if not self._worker.is_alive():
                    code = getattr(self._worker, "exitcode", None)
                    raise RuntimeError(f"the reader {self.kind} ended before frame {k} of {self.count}"
                                       + ("" if code is None else f" (exit code {code})")) from None

    def close(self) -> None:
        """Stop the worker (it may be blocked on a full queue: drain it) and wait for it."""
        if self._worker is None:
            return
        self._stop.set()
        while self._worker.is_alive():
            try:
                self._queue.get(timeout=0.05)
            except queue.Empty:
                pass
            self._worker.join(timeout=0.05)
        self._worker = None

    def __enter__(self) -> "ReadAhead[T]":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
