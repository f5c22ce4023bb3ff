"""The TUI's work off the event loop: loading a study and streaming its sweep.

Blocking work (parse, compile, the numba kernel) runs in a *daemon* thread that is never
joined: a thread inside a numba call cannot be interrupted, so cancelling (quit, a new run)
only stops listening to it. Its items reach the event loop through a queue; the sweep checks
the stop flag before it hands over each item, that is between chunks of
:data:`CHUNK_SECONDS`, and stops there. Nothing here computes: the sweep is the Study API's.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass

from hessdsl.results.store import Point
from hessdsl.solve.study import Objective, Study

# target solve time of one chunk, the longest a cancelled sweep runs on: each chunk pays for
# its own vehicle loop and kernel set-up, and at 0.1 s the paper study took 42 chunks
CHUNK_SECONDS = 0.3
# how long a thread holds the interpreter while another waits for it (Python's default is
# 5 ms): the sweep thread hands the kernel to native threads and takes the interpreter back
# many times per chunk, each time waiting for the event loop's rendering to let go; at 0.2 ms
# a value edit of the paper study's sweep took 0.4-0.8 s in the app instead of 0.5-1.4 s
SWITCH_INTERVAL_S = 0.0002


class Stopped(Exception):
    """Raised in the daemon thread when nobody listens any more: unwinds the solve."""


_END = object()


async def in_daemon_thread(produce: Callable[[Callable[[object], None]], None],
                           name: str) -> AsyncIterator[object]:
    """Run ``produce(emit)`` in a daemon thread; yield what it emits, as it emits it.

    When the consumer stops (its worker is cancelled, or it breaks out), the next ``emit``
    raises :class:`Stopped` in the thread; the thread is never waited for. An exception in
    ``produce`` is raised here."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()
    stop = threading.Event()

    def put(item) -> None:
        try:
            loop.call_soon_threadsafe(queue.put_nowait, item)
        except RuntimeError:  # the event loop is closed: the app has exited
            stop.set()

    def emit(item) -> None:
        if stop.is_set():
            raise Stopped
        put((item, None))

    def body() -> None:
        try:
            produce(emit)
        except Stopped:
            return
        except BaseException as err:  # noqa: BLE001 - handed to the consumer
            put((_END, err))
            return
        put((_END, None))

    threading.Thread(target=body, name=name, daemon=True).start()
    try:
        while True:
            item, err = await queue.get()
            if item is _END:
                if err is not None:
                    raise err
                return
            yield item
            await asyncio.sleep(0)  # a burst of items leaves the keys their turn
    finally:
        stop.set()


@dataclass(frozen=True)
class Finished:
    """The sweep's last item: its timings (from the Study) and the designs each kernel ran
    (Results.kernels)."""

    timings: dict[str, float]
    kernels: dict


def sweep(study: Study, objective: Objective, chunk: int | None,
          emit: Callable[[object], None]) -> None:
    """Solve every design of ``study``, emitting each chunk's :class:`Point` s as one list,
    then its :class:`Progress`, and at the end :class:`Finished`. A list per chunk, not an
    item per point: each item wakes the event loop, which then competes with this thread
    for the interpreter (the paper study's value edit: 303 wake-ups instead of a few). No
    time traces are kept (the app solves the selected design's again: Study.traces)."""
    t0 = time.perf_counter()
    chunk_points: list[Point] = []

    def progress(p) -> None:  # the chunk's points are all yielded: hand them over
        emit(chunk_points.copy())
        chunk_points.clear()
        emit(p)

    tally = study.new_results(objective)  # what the run says of itself (its kernels)
    stream: Iterator[Point] = study.points(
        objective, chunk=chunk, results=tally, on_progress=progress,
        chunk_seconds=None if chunk else CHUNK_SECONDS)
    chunk_points.extend(stream)
    emit(Finished(study.timings(time.perf_counter() - t0), tally.kernels))

