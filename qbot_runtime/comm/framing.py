"""Finding frames in a byte stream, and finding them again after damage.

Serial links deliver bytes, not frames: a read may end in the middle of a frame, a line may
carry garbage, a bit may flip. The Create's sensor stream, the Kobuki's packets and XBee API
frames (mode 1) share one way of reading them, :class:`ResyncParser`:

- bytes accumulate in a buffer and only complete frames are parsed, however the stream is
  split into reads (python-can's short-read bug is the lesson: never parse a partial frame);
- a frame starts with a header; from its first ``head_bytes`` bytes the subclass gives the
  frame's whole length (:meth:`ResyncParser._frame_length`), or None for an impossible
  length field;
- a complete frame is checked and decoded by :meth:`ResyncParser._check`, which returns the
  decoded value or the name of the counter its failure goes to;
- after a failure the search resumes one byte after the failed header, so a good frame that
  damage hid is still found; bytes outside any frame are skipped and counted.

Counters: ``frames`` delivered, ``bad_checksum``, ``malformed``, ``bad_length``,
``skipped_bytes``. A subclass may route them elsewhere by overriding :meth:`ResyncParser._count`.
"""

from __future__ import annotations

import abc


class ResyncParser(abc.ABC):
    """The frames of a byte stream (see the module docstring); subclass it per protocol."""

    HEADER: bytes = b""
    head_bytes: int = 1  #: bytes from the header's start that tell the frame's length
    length_counter: str = "bad_length"  #: where an impossible length field is counted

    def __init__(self):
        if not self.HEADER:
            raise TypeError(f"{type(self).__name__} has no HEADER")
        self._buf = bytearray()
        self.frames = 0
        self.bad_checksum = 0
        self.malformed = 0
        self.bad_length = 0
        self.skipped_bytes = 0

    @property
    def errors(self) -> int:
        """Damaged frames and skipped bytes seen so far."""
        return self.bad_checksum + self.malformed + self.bad_length + self.skipped_bytes

    # -- protocol hooks (each protocol's parser defines both) --------------------------------
    @abc.abstractmethod
    def _frame_length(self, buf: bytearray, i: int) -> int | None:
        """The whole length of the frame whose header is at ``buf[i]`` (at least
        ``head_bytes`` bytes are there); None when the length field is impossible."""

    @abc.abstractmethod
    def _check(self, frame: bytes):
        """The decoded frame, or the name of the counter its failure goes to
        (``"bad_checksum"``, ``"malformed"``)."""

    def _count(self, counter: str, n: int = 1) -> None:
        setattr(self, counter, getattr(self, counter) + n)

    # -- the search -----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget a partial frame (the counters are kept)."""
        self._buf.clear()

    def feed(self, data: bytes) -> list:
        """Add ``data``; return every frame it completed, decoded, oldest first."""
        buf = self._buf
        buf += data
        header, out, i, n = self.HEADER, [], 0, len(buf)
        while True:
            j = buf.find(header, i)
            if j < 0:
                keep = self._partial_header(buf, i)
                self._count("skipped_bytes", n - i - keep)
                i = n - keep
                break
            if j > i:
                self._count("skipped_bytes", j - i)
                i = j
            if n - i < self.head_bytes:
                break
            length = self._frame_length(buf, i)
            if length is None:
                self._count(self.length_counter)
                i += 1
                continue
            if n - i < length:
                break
            value = self._check(bytes(buf[i:i + length]))
            if isinstance(value, str):
                self._count(value)
                i += 1
                continue
            out.append(value)
            self._count("frames")
            i += length
        del buf[:i]
        return out

    def _partial_header(self, buf: bytearray, i: int) -> int:
        """How many bytes at the end of ``buf[i:]`` may be the start of a header."""
        header = self.HEADER
        for k in range(min(len(header) - 1, len(buf) - i), 0, -1):
            if buf.endswith(header[:k]):
                return k
        return 0
