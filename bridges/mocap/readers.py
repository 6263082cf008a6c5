"""Where raw mocap frames come from: the ``motioncapture`` library, or the simulated stream.

A :class:`FrameReader` opens a source, returns one :class:`~bridges.mocap.types.RawFrame`
per call to :meth:`FrameReader.read` (or None when ``timeout_s`` passes without one), and
closes. Both readers stamp frames with the station clock at reception.

* :class:`MotionCaptureReader` wraps ``motioncapture.connect(kind, options)`` (vicon,
  optitrack, qualisys, vrpn, ... and ``mock``). ``waitForNextFrame`` cannot time out, so
  a helper thread owns the library object, blocks in it (it releases the GIL) and hands
  each frame to ``read`` through a bounded queue. The library reports neither frame
  numbers nor capture times through Python, so latency is not measured for it.
* :class:`SimStreamReader` subscribes to :mod:`sim.mocap`'s FLMC stream over UDP and
  decodes it (the protocol is specified in that module; it is decoded here
  independently, so the two implementations check each other in the tests).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from bridges.mocap.types import MocapError, RawBody, RawFrame

_log = logging.getLogger(__name__)

MOTIONCAPTURE_TYPES = (
    "vicon",
    "optitrack",
    "optitrack_closed_source",
    "qualisys",
    "vrpn",
    "nokov",
    "motionanalysis",
    "fzmotion",
    "mock",
)
"""``motioncapture.connect`` types this reader accepts (a wheel may lack some SDKs)."""

# The FLMC protocol of sim.mocap, version 1 (little-endian).
FLMC_VERSION = 1
_HEADER = struct.Struct("<4sHHIdd")
_CONTROL = struct.Struct("<4sHH")
_BODY = struct.Struct("<d3d4dB")
_NOT_TRACKED = 1


class FrameReader(Protocol):
    """A source of raw mocap frames (used by one thread)."""

    description: str

    def open(self) -> None:
        """Connect. Raises :class:`MocapError` if the source cannot be opened."""
        ...

    def read(self, timeout_s: float) -> RawFrame | None:
        """The next frame, or None after ``timeout_s`` without one."""
        ...

    def close(self) -> None:
        """Disconnect (idempotent)."""
        ...

    @property
    def malformed(self) -> int:
        """Datagrams or frames that could not be decoded, so far."""
        ...

    @property
    def overflows(self) -> int:
        """Frames dropped because nobody read them in time, so far."""
        ...


def mock_rigid_bodies(bodies: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> str:
    """The ``rigid_bodies`` option of ``motioncapture``'s ``mock`` type.

    Args:
        bodies: name -> (position x, y, z in m, quaternion w, x, y, z).

    Returns:
        ``"name(x,y,z,qw,qx,qy,qz);..."`` (the library parses it with sscanf).
    """
    items = []
    for name, (position, quaternion) in bodies.items():
        if not name or any(c in name for c in "();,"):
            raise ValueError(f"mock body name {name!r} cannot be encoded")
        numbers = ",".join(repr(float(v)) for v in (*position, *quaternion))
        items.append(f"{name}({numbers})")
    return ";".join(items)


class MotionCaptureReader:
    """Frames from the ``motioncapture`` library (the one Crazyswarm2 uses).

    Args:
        kind: One of :data:`MOTIONCAPTURE_TYPES`.
        options: ``motioncapture.connect`` options (all strings), e.g.
            ``{"hostname": "10.0.0.5"}``, or for ``mock``
            ``{"rigid_bodies": mock_rigid_bodies(...), "frequency": "100"}``.
        clock: Station monotonic clock (s).
        open_timeout_s: How long :meth:`open` waits for ``motioncapture.connect``.
        queue_frames: Frames buffered between the helper thread and :meth:`read`.

    Raises:
        ValueError: Unknown ``kind``.
    """

    def __init__(
        self,
        kind: str,
        *,
        options: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        open_timeout_s: float = 10.0,
        queue_frames: int = 256,
    ) -> None:
        if kind not in MOTIONCAPTURE_TYPES:
            raise ValueError(f"unknown motioncapture type {kind!r} (have {MOTIONCAPTURE_TYPES})")
        self.kind = kind
        self.options = {str(k): str(v) for k, v in (options or {}).items()}
        host = self.options.get("hostname")
        self.description = f"{kind}@{host}" if host else kind
        self._clock = clock
        self._open_timeout_s = open_timeout_s
        self._frames: queue.Queue[RawFrame] = queue.Queue(maxsize=queue_frames)
        self._opened = threading.Event()
        self._stop = threading.Event()
        self._open_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._overflows = 0
        self._malformed = 0
        self.read_error: BaseException | None = None

    @property
    def malformed(self) -> int:
        """Frames whose rigid bodies could not be converted."""
        return self._malformed

    @property
    def overflows(self) -> int:
        """Frames dropped because the queue to :meth:`read` was full."""
        return self._overflows

    def open(self) -> None:
        """Connect through ``motioncapture.connect`` (on the helper thread).

        Raises:
            MocapError: The library is missing, the type is not compiled in, the
                connection failed, or it did not answer within ``open_timeout_s``.
        """
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name=f"mocap-{self.kind}", daemon=True)
        self._thread.start()
        if not self._opened.wait(self._open_timeout_s):
            self._stop.set()
            raise MocapError(self.description, f"no connection within {self._open_timeout_s:g} s")
        if self._open_error is not None:
            raise MocapError(self.description, f"cannot connect: {self._open_error}") from (
                self._open_error
            )

    def read(self, timeout_s: float) -> RawFrame | None:
        """The next frame, or None after ``timeout_s``.

        Raises:
            MocapError: The helper thread failed reading (the error is the cause).
        """
        try:
            return self._frames.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            if self.read_error is not None:
                raise MocapError(self.description, f"read failed: {self.read_error}") from (
                    self.read_error
                )
            return None

    def close(self) -> None:
        """Stop the helper thread after its current frame (it may block in the library
        until one arrives; it is a daemon)."""
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout=1.0)

    def _run(self) -> None:
        try:
            import motioncapture

            mc: Any = motioncapture.connect(self.kind, self.options)
        except BaseException as e:  # ImportError, RuntimeError("Unknown motion capture type!")
            self._open_error = e
            self._opened.set()
            return
        self._opened.set()
        try:
            while not self._stop.is_set():
                mc.waitForNextFrame()  # releases the GIL while it waits
                now = self._clock()
                frame = self._convert(mc.rigidBodies, now)
                if frame is None:
                    continue
                try:
                    self._frames.put_nowait(frame)
                except queue.Full:
                    self._overflows += 1
        except BaseException as e:  # kept for read(), which raises it as a MocapError
            self.read_error = e
            _log.exception("%s: reading failed", self.description)

    def _convert(self, rigid_bodies: Mapping[str, Any], now: float) -> RawFrame | None:
        bodies = []
        try:
            for name, body in rigid_bodies.items():
                q = body.rotation
                bodies.append(
                    RawBody(
                        str(name),
                        np.asarray(body.position, dtype=np.float64),
                        np.array([q.w, q.x, q.y, q.z], dtype=np.float64),
                    )
                )
        except (AttributeError, TypeError, ValueError) as e:
            self._malformed += 1
            _log.debug("%s: bad frame: %r", self.description, e)
            return None
        return RawFrame(now, tuple(bodies))


def decode_flmc(datagram: bytes, receive_time_s: float, *, offset_s: float | None) -> RawFrame:
    """Decode one FLMC frame datagram (:mod:`sim.mocap`'s protocol, version 1).

    Args:
        datagram: The datagram.
        receive_time_s: Station time of reception.
        offset_s: Station-minus-server clock offset, or None if unknown: the offset is
            then taken as ``receive - send`` (no transport delay) and the latency is the
            server-side part only (capture to send).

    Raises:
        ValueError: If it is not a well-formed version-1 frame.
    """
    if len(datagram) < _HEADER.size:
        raise ValueError("shorter than a header")
    magic, version, count, number, capture_s, send_s = _HEADER.unpack_from(datagram)
    if magic != b"FLMC" or version != FLMC_VERSION:
        raise ValueError(f"not an FLMC v{FLMC_VERSION} frame ({magic!r} v{version})")
    if not (math.isfinite(capture_s) and math.isfinite(send_s)):
        raise ValueError("non-finite frame times")
    shift = (receive_time_s - send_s) if offset_s is None else offset_s
    offset = _HEADER.size
    bodies = []
    for _ in range(count):
        if offset >= len(datagram):
            raise ValueError("truncated body list")
        length = datagram[offset]
        offset += 1
        name_bytes = datagram[offset : offset + length]
        if length == 0 or len(name_bytes) != length:
            raise ValueError("bad body name")
        name = name_bytes.decode("utf-8")
        offset += length
        if offset + _BODY.size > len(datagram):
            raise ValueError("truncated body")
        body_s, x, y, z, qw, qx, qy, qz, flags = _BODY.unpack_from(datagram, offset)
        offset += _BODY.size
        if flags & _NOT_TRACKED:
            x = y = z = math.nan
        bodies.append(
            RawBody(
                name,
                np.array([x, y, z]),
                np.array([qw, qx, qy, qz]),
                body_s + shift if math.isfinite(body_s) else None,
            )
        )
    if offset != len(datagram):
        raise ValueError("trailing bytes")
    capture_station_s = capture_s + shift
    return RawFrame(
        receive_time_s,
        tuple(bodies),
        frame_number=number,
        capture_time_s=capture_station_s,
        latency_s=receive_time_s - capture_station_s,
    )


class SimStreamReader:
    """Frames from :mod:`sim.mocap`'s FLMC stream over UDP.

    Args:
        server: (host, port) of the simulated mocap.
        clock: Station monotonic clock (s).
        shared_clock: The server stamps frames with this same clock (it runs on this
            host with ``time.monotonic``): latencies are then end to end. Otherwise
            only the server-side latency (capture to send) is known.
        bind_host: Local address to receive on.
        subscribe_period_s: How often the subscription is renewed.
        receive_buffer_bytes: Requested socket receive buffer.
    """

    def __init__(
        self,
        server: tuple[str, int],
        *,
        clock: Callable[[], float] = time.monotonic,
        shared_clock: bool = True,
        bind_host: str = "127.0.0.1",
        subscribe_period_s: float = 1.0,
        receive_buffer_bytes: int = 1 << 20,
    ) -> None:
        self.server = (str(server[0]), int(server[1]))
        self.description = f"sim@{self.server[0]}:{self.server[1]}"
        self._clock = clock
        self._shared = shared_clock
        self._bind_host = bind_host
        self._subscribe_period_s = subscribe_period_s
        self._buffer_bytes = receive_buffer_bytes
        self._sock: socket.socket | None = None
        self._next_subscribe_s = -math.inf
        self._malformed = 0
        self.datagrams = 0

    @property
    def malformed(self) -> int:
        """Datagrams that were not FLMC v1 frames."""
        return self._malformed

    @property
    def overflows(self) -> int:
        """Always 0: the kernel drops what the reader misses; those show as frame gaps."""
        return 0

    def open(self) -> None:
        """Bind a local UDP socket and subscribe.

        Raises:
            MocapError: The socket cannot be bound or the subscription sent.
        """
        if self._sock is not None:
            return
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self._buffer_bytes)
            sock.bind((self._bind_host, 0))
            sock.setblocking(False)
        except OSError as e:
            raise MocapError(self.description, f"cannot bind a UDP socket: {e}") from e
        self._sock = sock
        self._subscribe(self._clock(), strict=True)

    def _subscribe(self, now: float, *, strict: bool = False) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(_CONTROL.pack(b"FLMS", FLMC_VERSION, 0), self.server)
        except OSError as e:
            if strict:
                raise MocapError(self.description, f"cannot subscribe: {e}") from e
            _log.debug("%s: subscribe: %s", self.description, e)
        self._next_subscribe_s = now + self._subscribe_period_s

    def read(self, timeout_s: float) -> RawFrame | None:
        """The next frame, or None after ``timeout_s``.

        Raises:
            MocapError: Not open.
        """
        sock = self._sock
        if sock is None:
            raise MocapError(self.description, "not open")
        deadline = self._clock() + max(0.0, timeout_s)
        while True:
            now = self._clock()
            if now >= self._next_subscribe_s:
                self._subscribe(now)
            try:
                data = sock.recv(65535)
            except BlockingIOError:
                remaining = min(deadline, self._next_subscribe_s) - now
                if now >= deadline:
                    return None
                select.select([sock], [], [], max(0.0, remaining))
                continue
            except OSError as e:  # ICMP port unreachable while the server is down
                _log.debug("%s: recv: %s", self.description, e)
                if self._clock() >= deadline:
                    return None
                continue
            self.datagrams += 1
            received = self._clock()
            try:
                return decode_flmc(data, received, offset_s=0.0 if self._shared else None)
            except (ValueError, UnicodeDecodeError, struct.error) as e:
                self._malformed += 1
                _log.debug("%s: malformed datagram: %s", self.description, e)
                if received >= deadline:
                    return None

    def close(self) -> None:
        """Unsubscribe (best effort) and close the socket."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        with contextlib.suppress(OSError):
            sock.sendto(_CONTROL.pack(b"FLMU", FLMC_VERSION, 0), self.server)
        sock.close()


__all__ = [
    "MOTIONCAPTURE_TYPES",
    "FrameReader",
    "MotionCaptureReader",
    "SimStreamReader",
    "decode_flmc",
    "mock_rigid_bodies",
]
