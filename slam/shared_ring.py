"""A ring of bytes in shared memory that carries pickled objects' arrays between two processes.

The odometry process hands every registered sweep to the build process (~0.45 MB of points,
intensities and times on orchard-summer, ~0.7 MB indoor). Through a pipe each byte is copied
four times (pickled, written, read, unpickled) with a system call per 64 kB and a context
switch each time the pipe fills (42 k in the odometry process on the indoor bag, 9 k through
the ring; docs/benchmarks.md). Here the arrays travel out of band (pickle protocol 5): the
writer copies them into the ring and sends the small remainder of the pickle and the arrays'
places over the queue; the reader copies them out.

One writer and one reader, messages taken in the order they were put. The first 8 bytes of
the segment hold how far the reader has taken (an aligned int64 only the reader writes), the
writer's own count how far it has written; the writer waits while the ring lacks room.
"""

from __future__ import annotations

import pickle
from typing import Callable

_HEADER = 8  # the reader's int64 count of bytes taken
_IN_BAND = 4096  # smaller arrays (poses, Hessians) stay in the pickle


class SharedRing:
    """``SharedRing(capacity)`` creates the segment (the reader's side, which unlinks it);
    ``SharedRing(name=...)`` attaches to it (the writer's)."""

    def __init__(self, capacity: int = 0, name: str | None = None) -> None:
        import numpy as np
        from multiprocessing import shared_memory

        if name is None:
            self._memory = shared_memory.SharedMemory(create=True, size=_HEADER + capacity)
        else:
            self._memory = shared_memory.SharedMemory(name=name)
        self.capacity = self._memory.size - _HEADER
        self._taken = np.ndarray((1,), dtype=np.int64, buffer=self._memory.buf[:_HEADER])
        if name is None:
            self._taken[0] = 0
        self._data = self._memory.buf[_HEADER:]
        self._written = 0

    @property
    def name(self) -> str:
        return self._memory.name

    def fill(self) -> float:
        """Share of the ring the reader has yet to take (writer's side)."""
        return (self._written - int(self._taken[0])) / self.capacity

    def put(self, obj: object, wait: Callable[[], None]) -> tuple[bytes, list[tuple[int, int]] | None]:
        """``obj`` pickled, its arrays written to the ring: (pickle, their places) for
        ``take``. ``wait()`` is called while the ring is full; it may raise to give up. Arrays
        that could never fit go in the pickle (places None)."""
        buffers: list[pickle.PickleBuffer] = []

        def out_of_band(buffer: pickle.PickleBuffer) -> bool:
            if buffer.raw().nbytes < _IN_BAND:
                return True
            buffers.append(buffer)
            return False

        data = pickle.dumps(obj, protocol=5, buffer_callback=out_of_band)
        views = [buffer.raw() for buffer in buffers]
        if sum(view.nbytes for view in views) > self.capacity // 2:
            return pickle.dumps(obj, protocol=5), None
        places = []
        for view in views:
            size = view.nbytes
            start = self._written % self.capacity
            if start + size > self.capacity:  # no room before the end: start over at the beginning
                self._written += self.capacity - start
                start = 0
            while self._written + size - int(self._taken[0]) > self.capacity:
                wait()
            self._data[start:start + size] = view
            places.append((self._written, size))
            self._written += size
        return data, places

    def take(self, data: bytes, places: list[tuple[int, int]] | None) -> object:
        """The object ``put`` returned ``data`` and ``places`` for (reader's side), its
        arrays copied out of the ring, whose room they free."""
        if places is None:
            return pickle.loads(data)
        buffers = [bytearray(self._data[start % self.capacity:start % self.capacity + size]) for start, size in places]
        if places:
            start, size = places[-1]
            self._taken[0] = start + size
        return pickle.loads(data, buffers=buffers)

    def close(self, unlink: bool = False) -> None:
        """Unmap the segment (and remove it: the side that created it)."""
        if self._memory is None:
            return
        del self._taken, self._data  # views of the mapping: it cannot close while they exist
        self._memory.close()
        if unlink:
            self._memory.unlink()
        self._memory = None
