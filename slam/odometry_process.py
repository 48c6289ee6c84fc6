"""Reading and odometry in a process of their own, streaming registered scans in order.

`map build` spends about half of its time reading and registering scans and the other half
on what it does with them (keyframes, places, descriptors, ICP verification). In one process
the halves barely overlap: small_gicp and Open3D hold the GIL while they work, so a second
thread doing the place work waited for the odometry at nearly every call (tried: on hku_mb
the keyframe stage took 7 s beside odometry instead of 1 s alone, and the build was no faster
than doing both in turn). Here the front end runs in a spawned child process and hands each
registered scan over a bounded queue (its arrays through shared memory, ``slam.shared_ring``),
so on two cores both halves run at once. Nothing downstream feeds back into odometry: the
results are those of running both in turn.
The child holds only the reader and the odometry's local map (~140 MiB); after the last scan
it hands that memory back and runs the caller's calls (``OdometryProcess.call``: the build's
report figures, on the core the odometry leaves free). It is spawned before it is told what
to read, and imports its libraries meanwhile: `map build` spawns it first thing, so that its
start overlaps with the parent's loading of the config and checking of the input (the first
scan came 0.2 s sooner on hku_mb_livox).
"""

from __future__ import annotations

import os
import pickle
import queue
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

from slam import preload_modules, release_freed_memory
from slam.errors import InputError
from slam.shared_ring import SharedRing

if TYPE_CHECKING:
    # Annotations only: importing this module must stay cheap (multiprocessing and little
    # else), as `map build` imports it to spawn the process before anything else.
    from slam.config import OdometryConfig
    from slam.odometry import OdometryStep

# How far registration may run ahead of the consumer, which bounds the scans in flight
# (memory: ~0.5 MB each for a 20 k-point sweep). Verifying a loop candidate takes the build
# process a few hundred milliseconds, during which 16 scans were not enough to keep the
# odometry going (measured in docs/benchmarks.md).
QUEUE_DEPTH = 64
# The shared memory the sweeps' arrays travel through (``slam.shared_ring``), which bounds
# the scans in flight too: ~36 of orchard-summer's, ~24 of the indoor bag's.
RING_BYTES = 16 << 20


@dataclass
class RegisteredScan:
    """One scan as the front end saw it: ``step`` is None for a scan skipped for having
    fewer than ``min_points`` valid points."""

    index: int
    stamp_ns: int
    step: OdometryStep | None


@dataclass
class FrontEndReport:
    """What the front end tells at its end: the reader's warnings and its own seconds."""

    warnings: list[str] = field(default_factory=list)
    read_seconds: float = 0.0
    odometry_seconds: float = 0.0


def _put(out, message: tuple, parent: int) -> None:
    # A build process killed outright (out of memory) would leave the queue full forever and
    # this process waiting on it: give up once the parent is gone.
    while True:
        try:
            out.put(message, timeout=1.0)
            return
        except queue.Full:
            if os.getppid() != parent:
                out.cancel_join_thread()  # its feeder is stuck on a pipe nobody reads
                raise SystemExit(1) from None


def _wait_until_taken(out, parent: int) -> None:
    # At exit this process flushes what it queued into the pipe first; with the parent gone
    # (a bag too short to fill the queue), nobody would ever read it.
    while not out.empty():
        if os.getppid() != parent:
            out.cancel_join_thread()
            return
        time.sleep(0.2)


# What reading and registering need, imported by the process as soon as it is spawned: its
# start then overlaps with the caller's (config, input checks) instead of following it.
_PRELOADED = (
    "numpy", "slam.config", "slam.io", "slam.odometry", "slam.odometry.gicp", "small_gicp",
    "rosbags.highlevel", "rosbags.typesys.stores.ros2_humble",  # the definitions bags without their own get
)


def _next_job(jobs, parent: int) -> tuple | None:
    # None: the caller closed the process without giving it an input, or is gone.
    while True:
        try:
            return jobs.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:
                return None


def _serve(jobs, out, parent: int) -> None:
    try:
        preload_modules(_PRELOADED)
    except BaseException:  # noqa: BLE001 -- told to the parent, which raises it
        _put(out, ("crash", traceback.format_exc()), parent)
        _wait_until_taken(out, parent)
        return
    while (job := _next_job(jobs, parent)) is not None:
        kind, *arguments = job
        if kind == "scans":
            *arguments, then_import = arguments
            _run_front_end(out, *arguments, parent)
            # The process stays for the caller's calls: its local map, freed, is handed back
            # (its resident memory counts with the build's).
            release_freed_memory()
            preload_modules(then_import)
        else:
            _run_call(out, *arguments, parent)
    _wait_until_taken(out, parent)


def _run_call(out, call: bytes, parent: int) -> None:
    # Unpickled and pickled here, not by the queues' feeder threads: one that fails there is
    # only printed, and the caller would wait for an answer forever.
    try:
        function, arguments = pickle.loads(call)  # the bytes of our own parent
        result = pickle.dumps(function(*arguments), pickle.HIGHEST_PROTOCOL)
    except BaseException as exc:  # noqa: BLE001 -- told to the parent, which raises it
        _put(out, ("call-error", f"{type(exc).__name__}: {exc}"), parent)
        return
    _put(out, ("result", result), parent)


def _falling_behind(out, ring: SharedRing, behind_at: int) -> bool:
    """Whether the consumer has left ``behind_at`` scans (half the queue) or half the ring untaken."""
    if ring.fill() >= 0.5:
        return True
    try:
        return out.qsize() >= behind_at
    except NotImplementedError:  # macOS has no sem_getvalue
        return False


def _wait_for_room(parent: int) -> None:
    # The ring is full until the build process takes a scan, which it does within
    # milliseconds, unless it is gone.
    if os.getppid() != parent:
        raise SystemExit(1)
    time.sleep(0.0005)


def _run_front_end(
    out, input_path: str, topic: str | None, scan_range: tuple | None, config: OdometryConfig, min_points: int,
    sweep_voxel: float | None, behind_at: int, ring_name: str, parent: int,
) -> None:
    ring: SharedRing | None = None
    try:
        ring = SharedRing(name=ring_name)
        from slam.io import open_source
        from slam.odometry import IntervalRegistration, make_odometry

        source = open_source(input_path, topic=topic, scan_range=scan_range)
        if config.max_threads == 0:
            # "All cores" less the one the build process keeps busy with the places: threads
            # beyond the free cores only wait for each other (measured in docs/benchmarks.md).
            config = config.model_copy(update={"max_threads": max(1, (os.cpu_count() or 1) - 1)})
        every = config.gicp.register_every if config.backend == "gicp" else 1
        odometry = IntervalRegistration(make_odometry(config), every, min_points)
        report = FrontEndReport()
        scans = iter(source)
        while True:
            start = time.perf_counter()
            scan = next(scans, None)
            read = time.perf_counter()
            report.read_seconds += read - start
            ready = odometry.add(scan) if scan is not None else odometry.finish()
            report.odometry_seconds += time.perf_counter() - read
            for done, step in ready:
                if step is not None and sweep_voxel is not None and _falling_behind(out, ring, behind_at):
                    # The consumer is the slower half: deskew its sample here, with time that
                    # would otherwise be spent waiting for room in the queue.
                    step.sweep.keep_sample(sweep_voxel)
                # Its arrays (float32 where that loses nothing, ``Sweep.__getstate__``) are
                # written to the ring, the rest of the pickle goes through the queue.
                registered = ring.put(
                    RegisteredScan(done.index, done.stamp_ns, step), wait=lambda: _wait_for_room(parent)
                )
                _put(out, ("scan", registered), parent)
            if scan is None:
                break
        report.warnings = list(source.info.warnings)
        _put(out, ("end", report), parent)
    except InputError as exc:
        _put(out, ("input-error", str(exc)), parent)
    except BaseException:  # noqa: BLE001 -- told to the parent, which raises it
        _put(out, ("crash", traceback.format_exc()), parent)
    finally:
        if ring is not None:
            ring.close()


class OdometryProcess:
    """Reading and odometry of one input in a child process. The process is spawned on
    entering the context and imports its libraries at once, so the caller can spawn it first
    and prepare meanwhile; ``scans(...)`` then hands it the input.

    An ``InputError`` of the child is raised again here with its message; any other failure
    as a ``RuntimeError`` carrying the child's traceback."""

    def __init__(self, queue_depth: int = QUEUE_DEPTH) -> None:
        import multiprocessing

        # Spawned, not forked: the parent may hold OpenMP and torch thread pools, which do not
        # survive a fork.
        context = multiprocessing.get_context("spawn")
        self._jobs = context.Queue(maxsize=1)
        self._queue = context.Queue(maxsize=queue_depth)
        self._queue_depth = queue_depth
        self._process = context.Process(
            target=_serve, name="loopmap-odometry", daemon=True, args=(self._jobs, self._queue, os.getpid()),
        )
        self._given = False
        self._ring: SharedRing | None = None  # while the scans stream
        self.report: FrontEndReport | None = None  # set once the scans have all been yielded

    def __enter__(self) -> "OdometryProcess":
        self._process.start()
        return self

    def __exit__(self, *exc) -> None:
        gone = not self._process.is_alive()
        if not gone:
            self._process.terminate()
        self._process.join()
        if gone:
            # It died before taking every job: one still in the pipe (a call's arguments,
            # beyond the pipe's buffer) would keep the feeder thread writing forever.
            self._jobs.cancel_join_thread()
        for channel in (self._jobs, self._queue):
            channel.close()
            channel.join_thread()
        # Dropped here, their semaphores are released now: `map` leaves without the
        # interpreter's teardown (pipelines.__main__.main), and the resource tracker would then
        # warn of them as leaked (and of the ring, if the scans did not stream to their end).
        self._jobs = self._queue = None
        self._close_ring()

    def _close_ring(self) -> None:
        if self._ring is not None:
            self._ring.close(unlink=True)
            self._ring = None

    def scans(
        self, input_path: str | Path, topic: str | None, scan_range: tuple | None,
        config: OdometryConfig, min_points: int, sweep_voxel: float | None = None,
        then_import: tuple[str, ...] = (),
    ) -> Iterator[RegisteredScan]:
        """The registered scans of ``input_path`` in order (opened as ``slam.io.open_source``
        does, windowed by ``scan_range`` = (start, stop[, step])); the process reads from now
        on, before the first scan is asked for. With ``sweep_voxel``, the only
        ``Sweep.deskewed_sample`` the caller takes, the process computes that sample itself
        (``Sweep.keep_sample``) whenever the caller falls behind it. After the last scan the
        process frees its local map and imports ``then_import``, for the calls to come."""
        if self._given:
            raise RuntimeError("an odometry process reads one input only")
        self._given = True
        behind_at = max(1, self._queue_depth // 2)
        self._ring = SharedRing(RING_BYTES)
        self._jobs.put((
            "scans", str(input_path), topic, scan_range, config, min_points, sweep_voxel, behind_at,
            self._ring.name, then_import,
        ))
        return self._stream()

    def call(self, function: Callable, *arguments) -> "PendingCall":
        """Run ``function(*arguments)`` in the process once it is done with the scans (both
        pickled; a function by its module and name): the caller's own work after the scans,
        on the core the odometry leaves free. The result is ``PendingCall.result()``; what
        cannot be pickled raises here."""
        self._jobs.put(("call", pickle.dumps((function, arguments), pickle.HIGHEST_PROTOCOL)))
        return PendingCall(self)

    def _next_message(self) -> tuple:
        while True:
            try:
                return self._queue.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive():
                    raise RuntimeError(
                        f"the odometry process ended without a word (exit code {self._process.exitcode})"
                    ) from None

    def _result(self):
        kind, payload = self._next_message()
        if kind == "call-error":
            raise RuntimeError(payload)
        if kind != "result":
            raise RuntimeError(f"the odometry process answered a call with {kind!r}")
        return pickle.loads(payload)  # the bytes of our own child

    def _stream(self) -> Iterator[RegisteredScan]:
        while True:
            kind, payload = self._next_message()
            if kind == "scan":
                yield self._ring.take(*payload)  # the bytes of our own child
            elif kind == "end":
                self.report = payload
                self._close_ring()  # its pages counted in both processes' memory
                return
            elif kind == "input-error":
                raise InputError(payload)
            else:
                raise RuntimeError(f"the odometry process failed:\n{payload}")


class PendingCall:
    """A call handed to an ``OdometryProcess``; ``result()`` waits for it, and raises a
    ``RuntimeError`` with the call's error, or when the process ended without answering."""

    def __init__(self, process: OdometryProcess) -> None:
        self._process = process

    def result(self):
        return self._process._result()
