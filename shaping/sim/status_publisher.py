"""The simulated robot's status, published from a process of its own.

A real FRI driver sends `lcmt_iiwa_status` every 5 ms whatever else the
robot's PC does. The simulated cell's physics and renderer hold the Python
interpreter for tens of milliseconds at a time, and on a loaded 2-core
machine a publishing *thread* beside them was starved past 50 ms (the
controller then stopped, rightly, with robot_status_timeout, and the
rehearsal tested the machine's load rather than the controller). So the
physics writes each arm's latest encoded status to a `StatusBoard` (a small
file-backed shared memory) and this process, with its own interpreter,
publishes whatever is there every period of wall time.

    python -m shaping.sim.status_publisher BOARD ENTRIES_JSON PERIOD PARENT_PID

(started by `StatusPublisher`; ENTRIES_JSON is [[lcm_url, channel], ...],
one per board slot). It stops when the board says so, or when its parent
is gone.

The board: a stop byte, then per slot a sequence number (a seqlock: odd
while the writer writes, even after; a reader keeps a copy made between
two equal even reads), a silent byte (the arm's status has stopped: the
robot went silent), the length and the bytes.
"""

from __future__ import annotations

import json
import mmap
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SLOT_BYTES = 2048  # an lcmt_iiwa_status of 7 joints encodes to under 500 bytes
# A slot's head, 16 bytes: the sequence number (8, at 0), the silent byte (at 8), the length (4, at 12).
# Each is stored by itself, in one aligned machine word (a memoryview cast: one store), never by
# struct.pack_into: that zero-fills the whole head before it writes the fields, and a reader between
# the two saw an even sequence with a length of 0, so an empty message went on the bus (CI: the
# controller stopped robot_message_invalid, "a message of 0 bytes", beside a second test worker).
_HEAD_BYTES = 16
_STRIDE = _HEAD_BYTES + SLOT_BYTES  # a multiple of 8: every slot's words stay aligned


class StatusBoard:
    """The latest encoded status per slot, shared between processes (module
    doc). `create` makes one (the writer's); `attach` opens it (the
    publisher's)."""

    def __init__(self, path: Path, slots: int, create: bool):
        self.path, self.slots = Path(path), slots
        size = 8 + slots * _STRIDE
        if create:
            with open(self.path, "wb") as f:
                f.write(b"\0" * size)
        self._file = open(self.path, "r+b")
        self._map = mmap.mmap(self._file.fileno(), size)
        self._words = memoryview(self._map).cast("Q")  # 8-byte words: the sequence numbers
        self._halves = memoryview(self._map).cast("I")  # 4-byte words: the lengths

    @classmethod
    def create(cls, slots: int) -> "StatusBoard":
        folder = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
        fd, name = tempfile.mkstemp(prefix="shaping_status_", dir=folder)
        os.close(fd)
        return cls(Path(name), slots, create=True)

    def _at(self, slot: int) -> int:
        if not 0 <= slot < self.slots:
            raise IndexError(f"status board slot {slot} of {self.slots}")
        return 8 + slot * _STRIDE

    def write(self, slot: int, data: bytes) -> None:
        if not 0 < len(data) <= SLOT_BYTES:
            raise ValueError(f"a status of {len(data)} bytes does not fit a {SLOT_BYTES}-byte slot")
        at = self._at(slot)
        seq = self._words[at // 8]
        self._words[at // 8] = seq + 1  # odd: being written
        self._halves[(at + 12) // 4] = len(data)
        self._map[at + _HEAD_BYTES:at + _HEAD_BYTES + len(data)] = data
        self._words[at // 8] = seq + 2

    def read(self, slot: int) -> bytes | None:
        """The slot's latest status, or None (nothing yet, silent, or being
        written twice over while we read: the next period reads it)."""
        at = self._at(slot)
        for _ in range(3):
            seq = self._words[at // 8]
            if self._map[at + 8] or seq == 0:
                return None
            n = self._halves[(at + 12) // 4]
            if seq % 2 or not 0 < n <= SLOT_BYTES:
                continue
            data = bytes(self._map[at + _HEAD_BYTES:at + _HEAD_BYTES + n])
            if self._words[at // 8] == seq:
                return data
        return None

    def silence(self, slot: int) -> None:
        self._map[self._at(slot) + 8] = 1

    @property
    def stopped(self) -> bool:
        return self._map[0] != 0

    def stop(self) -> None:
        self._map[0] = 1

    def close(self, unlink: bool = False) -> None:
        self._words.release()
        self._halves.release()
        self._map.close()
        self._file.close()
        if unlink:
            self.path.unlink(missing_ok=True)


class StatusPublisher:
    """The board and the process that publishes it (module doc): `write`
    from the physics, `silence` a slot, `close` at the end (the process
    stops, the board is removed). The process starts at the first write."""

    def __init__(self, entries: list[tuple[str, str]], period: float):
        self.entries, self.period = [tuple(e) for e in entries], float(period)
        self.board = StatusBoard.create(len(self.entries))
        self._proc: subprocess.Popen | None = None

    def write(self, slot: int, data: bytes) -> None:
        self.board.write(slot, data)
        if self._proc is None:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "shaping.sim.status_publisher", str(self.board.path),
                 json.dumps(self.entries), repr(self.period), str(os.getpid())],
                env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})

    def silence(self, slot: int) -> None:
        self.board.silence(slot)

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def close(self) -> None:
        self.board.stop()
        if self._proc is not None:
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self.board.close(unlink=True)


def publish(board: StatusBoard, entries: list, period: float, parent: int) -> None:
    """The publisher's loop: every `period` of wall time, each slot's latest
    status on its URL and channel, until the board stops or the parent is
    gone. A period it wakes late is not made up with a burst."""
    from pydrake.lcm import DrakeLcm

    lcms = {url: DrakeLcm(url) for url, _ in entries}
    next_t = time.monotonic()
    while not board.stopped and os.getppid() == parent:
        for slot, (url, channel) in enumerate(entries):
            data = board.read(slot)
            if data is not None:
                lcms[url].Publish(channel, data)
        next_t += period
        now = time.monotonic()
        if next_t < now - period:
            next_t = now
        time.sleep(max(0.0, next_t - now))


def main(argv=None) -> int:
    path, entries, period, parent = (argv or sys.argv[1:])[:4]
    entries = [tuple(e) for e in json.loads(entries)]
    board = StatusBoard(Path(path), len(entries), create=False)
    try:
        publish(board, entries, float(period), int(parent))
    finally:
        orphaned = not board.stopped  # the parent died without closing: nobody else removes the board
        board.close(unlink=orphaned)
    return 0


if __name__ == "__main__":
    sys.exit(main())
