"""A simulated motion-capture system: rigid-body poses streamed over UDP on 127.0.0.1.

The stream speaks a small documented binary protocol, "FLMC" (flock mocap), in the
spirit of NatNet's unicast mode and Crazyswarm's "mock" system: a client subscribes and
the server then sends it one datagram per frame. :mod:`bridges.mocap` has the adapter
(``SimStreamReader``) that turns it into the same frames as a vendor SDK. (A VRPN,
NatNet or Qualisys-RT server that ``motioncapture`` could read was not attempted: each
needs its connection handshake, model/sender descriptions and, for NatNet, multicast,
too much protocol surface to reproduce faithfully here.)

Protocol, version 1, all little-endian:

* Subscribe (client -> server): ``b"FLMS"``, u16 version = 1, u16 0 (8 bytes). The
  server streams to the sender's address; a subscription lapses after
  :data:`SUBSCRIPTION_TIMEOUT_S` (5 s) without another one (clients renew every 1 s).
  ``b"FLMU"`` in the same layout unsubscribes.
* Frame (server -> client): header ``<4sHHIdd``: ``b"FLMC"``, u16 version = 1,
  u16 body count, u32 frame number (consecutive from 0, wrapping), f64 capture time,
  f64 send time (both in seconds on the server's monotonic clock). Then per body:
  u8 name length n (1..64), n bytes of UTF-8 name, f64 the body's own capture time,
  3 × f64 position (m, mocap frame), 4 × f64 orientation quaternion (w, x, y, z),
  u8 flags (bit 0: not tracked this frame; its numbers are then NaN).

The server runs on its own thread (a steady grid at ``rate_hz``, 100 Hz by default).
Body poses come from a callback (world frame, z up), e.g. :func:`crazyflie_source` of a
running :class:`~sim.crazyflie.CrazyflieSimServer`, and are expressed in the mocap frame
through ``mocap_from_world`` (rotation and translation). Faults on demand, per body:
position noise, extra latency (the body's sample is that much older), dropouts (not in
the frame, or flagged not tracked), NaN values for a number of frames, a swap of two
bodies' names, a renamed (unknown) body; and for the whole stream: latency (frames held
back), the frame rate, a pause.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from groundstation.errors import ConfigError, GroundStationError
from sim.loop import SimLoop
from sim.process import parse_command, serve_process

if TYPE_CHECKING:
    from sim.crazyflie import CrazyflieSimServer

ARGUMENTS_SOURCE = "<arguments>"
PROTOCOL_VERSION = 1
FRAME_MAGIC = b"FLMC"
SUBSCRIBE_MAGIC = b"FLMS"
UNSUBSCRIBE_MAGIC = b"FLMU"
HEADER = struct.Struct("<4sHHIdd")
CONTROL = struct.Struct("<4sHH")
BODY_FIXED = struct.Struct("<d3d4dB")
MAX_NAME_BYTES = 64
MAX_DATAGRAM_BYTES = 65000
SUBSCRIPTION_TIMEOUT_S = 5.0
HISTORY_S = 2.0
"""Sample history kept per body for per-body latency (the most it can be delayed)."""
FLAG_NOT_TRACKED = 1


class SimMocapError(GroundStationError):
    """The simulated mocap cannot do what it was asked (not running, ...)."""


@dataclass(frozen=True, slots=True)
class BodySample:
    """One rigid body's true pose in the world frame (z up).

    Attributes:
        position_m: (x, y, z), m.
        quaternion_wxyz: Orientation (w, x, y, z), unit norm.
    """

    position_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


def yaw_sample(position_m: Sequence[float], yaw_rad: float) -> BodySample:
    """A :class:`BodySample` at ``position_m`` with heading ``yaw_rad`` (about z)."""
    x, y, z = (float(v) for v in position_m)
    return BodySample((x, y, z), (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)))


def crazyflie_source(server: CrazyflieSimServer) -> Callable[[], Mapping[str, BodySample]]:
    """Body samples from the true states of simulated Crazyflies (by vehicle name).

    Reads the snapshot the server publishes each physics step (never blocks).
    """

    def sample() -> Mapping[str, BodySample]:
        return {s.name: yaw_sample(s.position_m, s.yaw_rad) for s in server.states()}

    return sample


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _rotation_quaternion(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of a proper rotation matrix."""
    m = rotation
    trace = float(np.trace(m))
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.array(q, dtype=np.float64)
    return out / np.linalg.norm(out)


@dataclass(slots=True)
class _BodyFaults:
    noise_m: float = 0.0
    latency_s: float = 0.0
    dropout_until_s: float = -math.inf
    dropout_flagged: bool = False  # report "not tracked" instead of leaving it out
    nan_frames: int = 0
    rename_to: str | None = None
    rename_frames: int = 0


@dataclass(frozen=True, slots=True)
class MocapCounts:
    """What the simulated mocap did.

    Attributes:
        frames_built: Frames captured.
        frames_sent: Datagrams sent (one per frame and subscriber or destination).
        send_errors: Failed sends.
        subscriptions: Subscribe requests received.
        malformed_requests: Datagrams that were not a subscribe/unsubscribe.
        bodies_dropped: Body records left out (dropouts).
        nan_bodies: Body records sent with NaN values.
        swapped_frames: Frames with two names swapped.
        renamed_bodies: Body records sent under another name.
    """

    frames_built: int = 0
    frames_sent: int = 0
    send_errors: int = 0
    subscriptions: int = 0
    malformed_requests: int = 0
    bodies_dropped: int = 0
    nan_bodies: int = 0
    swapped_frames: int = 0
    renamed_bodies: int = 0


_COUNT_NAMES = tuple(MocapCounts.__dataclass_fields__)


def encode_frame(
    frame_number: int,
    capture_time_s: float,
    send_time_s: float,
    bodies: Sequence[tuple[str, float, Sequence[float], Sequence[float], int]],
) -> bytes:
    """One frame datagram of the FLMC protocol (see the module docstring).

    Args:
        frame_number: Frame counter (taken modulo 2³²).
        capture_time_s: Capture time of the frame, s (server clock).
        send_time_s: Send time, s (server clock).
        bodies: (name, capture time, position (3), quaternion w-x-y-z (4), flags) each.

    Raises:
        ValueError: A name is empty or longer than 64 UTF-8 bytes, or the frame does not
            fit in one datagram.
    """
    parts = [
        HEADER.pack(
            FRAME_MAGIC,
            PROTOCOL_VERSION,
            len(bodies),
            frame_number & 0xFFFFFFFF,
            capture_time_s,
            send_time_s,
        )
    ]
    for name, body_time, position, quaternion, flags in bodies:
        raw = name.encode("utf-8")
        if not 1 <= len(raw) <= MAX_NAME_BYTES:
            raise ValueError(f"body name must be 1..{MAX_NAME_BYTES} UTF-8 bytes: {name!r}")
        parts.append(bytes([len(raw)]) + raw)
        parts.append(BODY_FIXED.pack(body_time, *position, *quaternion, flags))
    data = b"".join(parts)
    if len(data) > MAX_DATAGRAM_BYTES:
        raise ValueError(f"frame of {len(data)} bytes does not fit in one datagram")
    return data


def set_send_time(datagram: bytes, send_time_s: float) -> bytes:
    """``datagram`` with its header's send time replaced (frames held back for latency)."""
    magic, version, count, number, capture, _ = HEADER.unpack_from(datagram)
    return (
        HEADER.pack(magic, version, count, number, capture, send_time_s) + datagram[HEADER.size :]
    )


class MocapFrameBuilder:
    """The pure core of the simulated mocap: samples in, one encoded frame out, faults applied.

    Not thread-safe; owns no socket and reads no clock (times are passed in).

    Args:
        mocap_from_world_rotation: 3×3 rotation R with ``p_mocap = R p_world + t``.
        mocap_from_world_translation_m: Translation t, m.
        seed: Seed of the noise generator.
    """

    def __init__(
        self,
        *,
        mocap_from_world_rotation: Sequence[Sequence[float]] | np.ndarray | None = None,
        mocap_from_world_translation_m: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        seed: int = 0,
    ) -> None:
        rotation = (
            np.eye(3)
            if mocap_from_world_rotation is None
            else np.array(mocap_from_world_rotation, dtype=np.float64)
        )
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
            raise ConfigError(ARGUMENTS_SOURCE, "mocap_from_world", "rotation must be orthonormal")
        if np.linalg.det(rotation) < 0.0:
            raise ConfigError(ARGUMENTS_SOURCE, "mocap_from_world", "rotation must be proper")
        translation = np.array(mocap_from_world_translation_m, dtype=np.float64)
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise ConfigError(ARGUMENTS_SOURCE, "mocap_from_world", "translation: 3 finite numbers")
        self._rotation = rotation
        self._rotation_q = _rotation_quaternion(rotation)
        self._translation = translation
        self._rng = np.random.default_rng(seed)
        self._frame_number = 0
        self._faults: dict[str, _BodyFaults] = {}
        self._swap: tuple[str, str, int] | None = None
        self._history: dict[str, deque[tuple[float, BodySample]]] = {}
        self._counts = dict.fromkeys(_COUNT_NAMES, 0)

    @property
    def counts(self) -> dict[str, int]:
        """Counters (a copy)."""
        return dict(self._counts)

    def count(self, name: str, increment: int = 1) -> None:
        """Add to one of the :class:`MocapCounts` counters (for the server's own)."""
        self._counts[name] += increment

    def _body(self, name: str) -> _BodyFaults:
        return self._faults.setdefault(name, _BodyFaults())

    # ---- faults ------------------------------------------------------------------

    def set_noise(self, name: str, std_m: float) -> None:
        """Gaussian position noise of body ``name`` (standard deviation per axis, m)."""
        self._body(name).noise_m = _non_negative(std_m, "noise")

    def set_body_latency(self, name: str, latency_s: float) -> None:
        """Report body ``name`` ``latency_s`` late: its sample (and time) that much older."""
        value = _non_negative(latency_s, "latency")
        if value > HISTORY_S:
            raise ConfigError(ARGUMENTS_SOURCE, "latency", f"at most {HISTORY_S} s per body")
        self._body(name).latency_s = value

    def dropout(self, name: str, until_s: float, *, flagged: bool = False) -> None:
        """Leave body ``name`` out of frames captured before ``until_s`` (server time).

        Args:
            name: Body name.
            until_s: End of the dropout (``math.inf``: until :meth:`restore_body`).
            flagged: Send it flagged "not tracked" with NaN numbers instead of leaving
                it out.
        """
        faults = self._body(name)
        faults.dropout_until_s = float(until_s)
        faults.dropout_flagged = bool(flagged)

    def restore_body(self, name: str) -> None:
        """End a dropout of body ``name`` now."""
        self._body(name).dropout_until_s = -math.inf

    def nan_frames(self, name: str, frames: int) -> None:
        """Send body ``name`` with NaN position and orientation in the next ``frames`` frames."""
        self._body(name).nan_frames = _count(frames, "nan")

    def swap_names(self, first: str, second: str, frames: int) -> None:
        """Swap the names of two bodies in the next ``frames`` frames."""
        if first == second:
            raise ConfigError(ARGUMENTS_SOURCE, "swap", "swap needs two different bodies")
        self._swap = (first, second, _count(frames, "swap"))

    def rename(self, name: str, new_name: str, frames: int) -> None:
        """Send body ``name`` as ``new_name`` (e.g. unknown) in the next ``frames`` frames."""
        if not 1 <= len(new_name.encode("utf-8")) <= MAX_NAME_BYTES:
            raise ConfigError(ARGUMENTS_SOURCE, "rename", f"bad name {new_name!r}")
        faults = self._body(name)
        faults.rename_to = new_name
        faults.rename_frames = _count(frames, "rename")

    # ---- frames ------------------------------------------------------------------

    def build(self, now_s: float, samples: Mapping[str, BodySample]) -> bytes:
        """Capture one frame at ``now_s`` (server time) from the true ``samples``.

        Returns:
            The encoded datagram (send time = capture time; the server restamps it).
        """
        records: list[tuple[str, float, Sequence[float], Sequence[float], int]] = []
        swap = self._swap
        if swap is not None:
            self._counts["swapped_frames"] += 1
        for name in sorted(samples):
            history = self._history.setdefault(name, deque())
            history.append((now_s, samples[name]))
            while len(history) > 1 and history[1][0] <= now_s - HISTORY_S:
                history.popleft()
            faults = self._faults.get(name) or _BodyFaults()
            if now_s < faults.dropout_until_s and not faults.dropout_flagged:
                self._counts["bodies_dropped"] += 1
                continue
            body_time, sample = self._delayed(history, now_s - faults.latency_s)
            position = self._rotation @ np.array(sample.position_m) + self._translation
            quaternion = _quat_multiply(self._rotation_q, np.array(sample.quaternion_wxyz))
            if faults.noise_m > 0.0:
                position = position + self._rng.normal(0.0, faults.noise_m, 3)
            flags = 0
            if now_s < faults.dropout_until_s:
                flags = FLAG_NOT_TRACKED
                position = np.full(3, math.nan)
                quaternion = np.full(4, math.nan)
            elif faults.nan_frames > 0:
                faults.nan_frames -= 1
                self._counts["nan_bodies"] += 1
                position = np.full(3, math.nan)
                quaternion = np.full(4, math.nan)
            out_name = name
            if faults.rename_frames > 0 and faults.rename_to is not None:
                faults.rename_frames -= 1
                self._counts["renamed_bodies"] += 1
                out_name = faults.rename_to
            elif swap is not None and name in swap[:2]:
                out_name = swap[1] if name == swap[0] else swap[0]
            records.append((out_name, body_time, tuple(position), tuple(quaternion), flags))
        if swap is not None:
            remaining = swap[2] - 1
            self._swap = (swap[0], swap[1], remaining) if remaining > 0 else None
        data = encode_frame(self._frame_number, now_s, now_s, records)
        self._frame_number += 1
        self._counts["frames_built"] += 1
        return data

    @staticmethod
    def _delayed(history: deque[tuple[float, BodySample]], at_s: float) -> tuple[float, BodySample]:
        chosen = history[0]
        for entry in history:
            if entry[0] <= at_s + 1e-9:
                chosen = entry
            else:
                break
        return chosen


def _non_negative(value: float, key: str) -> float:
    out = float(value)
    if not (math.isfinite(out) and out >= 0.0):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be finite and >= 0, got {value!r}")
    return out


def _count(value: int, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1_000_000:
        raise ConfigError(ARGUMENTS_SOURCE, key, f"frames must be in [1, 1e6], got {value!r}")
    return value


# ====================================================================== the server

Address = tuple[str, int]


@dataclass(slots=True)
class _Subscriber:
    address: Address
    last_seen_s: float
    frames_sent: int = 0


@dataclass(frozen=True, slots=True)
class SubscriberState:
    """One client of the stream.

    Attributes:
        address: Where frames go.
        frames_sent: Frames sent to it.
        fixed: A fixed destination (never lapses) rather than a subscriber.
    """

    address: Address
    frames_sent: int
    fixed: bool


@dataclass(frozen=True, slots=True)
class MocapServerState:
    """A snapshot of the simulated mocap.

    Attributes:
        port: Its UDP port on the host it is bound to.
        rate_hz: Current frame rate.
        latency_s: Current stream latency (frames held back), s.
        paused: Whether frames are being captured.
        subscribers: Every client.
        counts: Counters.
    """

    port: int
    rate_hz: float
    latency_s: float
    paused: bool
    subscribers: tuple[SubscriberState, ...]
    counts: MocapCounts


@dataclass(slots=True)
class _Held:
    due_s: float
    datagram: bytes = field(repr=False)


class SimMocapServer(SimLoop):
    """The simulated mocap on one UDP socket, captured and sent by one loop thread.

    Every public method is safe to call from any thread (calls are handed to the loop).
    A test may :meth:`~sim.loop.SimLoop.open` it and turn its loop by hand
    (:meth:`~sim.loop.SimLoop.run_once`) on a clock it steps itself.

    Args:
        source: Returns the true world pose of every body, by name (called on the loop
            thread at each capture; must be quick and must not block).
        rate_hz: Frame rate (Hz).
        host: Address to bind (``"127.0.0.1"``).
        port: UDP port, or 0 for an ephemeral one.
        destinations: Fixed addresses that get every frame without subscribing.
        mocap_from_world_rotation: R with ``p_mocap = R p_world + t`` (identity if None).
        mocap_from_world_translation_m: t, m.
        seed: Seed of the noise generator.
        clock: Monotonic clock (s) of the loop and of the time stamps.

    Raises:
        ConfigError: On a non-positive rate or an invalid transform.
    """

    def __init__(
        self,
        source: Callable[[], Mapping[str, BodySample]],
        *,
        rate_hz: float = 100.0,
        host: str = "127.0.0.1",
        port: int = 0,
        destinations: Sequence[Address] = (),
        mocap_from_world_rotation: Sequence[Sequence[float]] | np.ndarray | None = None,
        mocap_from_world_translation_m: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._source = source
        self._period_s = 1.0 / _positive_rate(rate_hz)
        self._host = host
        self._port = int(port)
        self._destinations = tuple((str(h), int(p)) for h, p in destinations)
        self._builder = MocapFrameBuilder(
            mocap_from_world_rotation=mocap_from_world_rotation,
            mocap_from_world_translation_m=mocap_from_world_translation_m,
            seed=seed,
        )
        super().__init__(
            error=SimMocapError, name="mocap server", thread_name="sim-mocap", clock=clock
        )
        self._latency_s = 0.0
        self._paused = False
        self._sock: socket.socket | None = None
        self._subscribers: dict[Address, _Subscriber] = {}
        self._fixed: dict[Address, _Subscriber] = {}
        self._held: deque[_Held] = deque()
        self._next_frame_s = 0.0

    # ---- lifecycle -----------------------------------------------------------------

    @property
    def address(self) -> Address:
        """(host, port) the server listens on (after :meth:`start`)."""
        if self._sock is None:
            raise SimMocapError("mocap server not started")
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    # ---- state and faults ---------------------------------------------------------

    def state(self) -> MocapServerState:
        """A snapshot of the server."""
        return self._call(self._state)

    def set_rate(self, rate_hz: float) -> None:
        """Change the frame rate (Hz)."""
        period = 1.0 / _positive_rate(rate_hz)
        self._call(lambda: setattr(self, "_period_s", period))

    def set_latency(self, latency_s: float) -> None:
        """Hold every frame back ``latency_s`` before sending it (stream latency)."""
        value = _non_negative(latency_s, "latency")
        self._call(lambda: setattr(self, "_latency_s", value))

    def pause(self, paused: bool = True) -> None:
        """Stop (or resume) capturing frames: the stream goes silent."""
        self._call(lambda: setattr(self, "_paused", bool(paused)))

    def set_noise(self, name: str, std_m: float) -> None:
        """Position noise of body ``name`` (m, per axis)."""
        self._call(lambda: self._builder.set_noise(name, std_m))

    def set_body_latency(self, name: str, latency_s: float) -> None:
        """Extra latency of body ``name`` (its sample is that much older), s."""
        self._call(lambda: self._builder.set_body_latency(name, latency_s))

    def dropout(self, name: str, duration_s: float = math.inf, *, flagged: bool = False) -> None:
        """Drop body ``name`` from the frames for ``duration_s`` (default: until restored)."""
        duration = float(duration_s)
        if not duration > 0.0:
            raise ConfigError(
                ARGUMENTS_SOURCE, "dropout", f"duration must be > 0, got {duration_s!r}"
            )
        self._call(lambda: self._builder.dropout(name, self._clock() + duration, flagged=flagged))

    def restore_body(self, name: str) -> None:
        """End a dropout of body ``name``."""
        self._call(lambda: self._builder.restore_body(name))

    def nan_frames(self, name: str, frames: int = 1) -> None:
        """Send body ``name`` with NaN numbers in the next ``frames`` frames."""
        self._call(lambda: self._builder.nan_frames(name, frames))

    def swap_names(self, first: str, second: str, frames: int = 1) -> None:
        """Swap two bodies' names in the next ``frames`` frames."""
        self._call(lambda: self._builder.swap_names(first, second, frames))

    def rename(self, name: str, new_name: str, frames: int = 1) -> None:
        """Send body ``name`` as ``new_name`` in the next ``frames`` frames."""
        self._call(lambda: self._builder.rename(name, new_name, frames))

    # ---- internals ----------------------------------------------------------------

    def _state(self) -> MocapServerState:
        subs = [
            SubscriberState(s.address, s.frames_sent, False) for s in self._subscribers.values()
        ]
        subs += [SubscriberState(s.address, s.frames_sent, True) for s in self._fixed.values()]
        return MocapServerState(
            port=self.address[1],
            rate_hz=1.0 / self._period_s,
            latency_s=self._latency_s,
            paused=self._paused,
            subscribers=tuple(subs),
            counts=MocapCounts(**self._builder.counts),
        )

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self._host, self._port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock
        now = self._clock()
        self._fixed = {a: _Subscriber(a, now) for a in self._destinations}
        self._next_frame_s = now

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()

    def _readers(self) -> Mapping[int, Callable[[], None]]:
        assert self._sock is not None
        return {self._sock.fileno(): self._receive_requests}

    def _timeout_s(self, now_s: float) -> float:
        due = self._next_frame_s if not self._held else min(self._next_frame_s, self._held[0].due_s)
        return max(0.0, due - now_s)

    def _tick(self, now_s: float) -> None:
        if now_s >= self._next_frame_s:
            if not self._paused:
                datagram = self._builder.build(now_s, self._source())
                self._held.append(_Held(now_s + self._latency_s, datagram))
            self._next_frame_s += self._period_s
            if self._next_frame_s <= now_s:  # fell behind by a whole period: restart the grid
                self._next_frame_s = now_s + self._period_s
        self._send_due(self._clock())

    def _send_due(self, now: float) -> None:
        assert self._sock is not None
        while self._held and self._held[0].due_s <= now:
            datagram = set_send_time(self._held.popleft().datagram, self._clock())
            expired = [
                a
                for a, s in self._subscribers.items()
                if now - s.last_seen_s > SUBSCRIPTION_TIMEOUT_S
            ]
            for address in expired:
                del self._subscribers[address]
            for target in (*self._subscribers.values(), *self._fixed.values()):
                try:
                    self._sock.sendto(datagram, target.address)
                    target.frames_sent += 1
                    self._builder.count("frames_sent")
                except OSError:
                    self._builder.count("send_errors")

    def _receive_requests(self) -> None:
        assert self._sock is not None
        for _ in range(64):
            try:
                data, address = self._sock.recvfrom(2048)
            except BlockingIOError:
                return
            except OSError:
                self._builder.count("send_errors")  # e.g. ICMP from a vanished client
                continue
            peer = (str(address[0]), int(address[1]))
            if len(data) != CONTROL.size:
                self._builder.count("malformed_requests")
                continue
            magic, version, _ = CONTROL.unpack(data)
            if version != PROTOCOL_VERSION or magic not in (SUBSCRIBE_MAGIC, UNSUBSCRIBE_MAGIC):
                self._builder.count("malformed_requests")
            elif magic == SUBSCRIBE_MAGIC:
                self._builder.count("subscriptions")
                sub = self._subscribers.get(peer)
                if sub is None:
                    self._subscribers[peer] = _Subscriber(peer, self._clock())
                else:
                    sub.last_seen_s = self._clock()
            else:
                self._subscribers.pop(peer, None)


def _positive_rate(rate_hz: float) -> float:
    value = float(rate_hz)
    if not (math.isfinite(value) and 0.0 < value <= 1000.0):
        raise ConfigError(ARGUMENTS_SOURCE, "rate_hz", f"must be in (0, 1000] Hz, got {rate_hz!r}")
    return value


# ====================================================================== command line


def circle_scene(
    count: int,
    *,
    radius_m: float = 1.0,
    speed_mps: float = 0.5,
    clock: Callable[[], float] = time.monotonic,
) -> Callable[[], Mapping[str, BodySample]]:
    """``count`` bodies ``cf1``, ``cf2``, ... flying one circle each (z = 1 m), facing along it.

    Circle i is centred at (3i, 0); bodies move at ``speed_mps`` on radius ``radius_m``.
    """
    t0 = clock()
    omega = speed_mps / radius_m

    def sample() -> Mapping[str, BodySample]:
        angle = omega * (clock() - t0)
        return {
            f"cf{i + 1}": yaw_sample(
                (3.0 * i + radius_m * math.cos(angle + i), radius_m * math.sin(angle + i), 1.0),
                angle + i + math.pi / 2,
            )
            for i in range(count)
        }

    return sample


_ARITY = {
    "state": 0,
    "rate": 1,
    "latency": 1,
    "noise": 2,
    "body-latency": 2,
    "dropout": 2,
    "restore": 1,
    "nan": 2,
    "swap": 3,
    "rename": 3,
    "pause": 0,
    "resume": 0,
    "quit": 0,
}


def execute_command(server: SimMocapServer, line: str) -> tuple[str, bool]:
    """Run one stdin command (see :func:`main`); the answer line and whether to quit."""
    parsed = parse_command(line, _ARITY)
    if isinstance(parsed, str):
        return parsed, False
    name, args = parsed
    if name == "quit":
        return "ok quit", True
    try:
        if name == "state":
            state = server.state()
            payload = {
                "rate_hz": state.rate_hz,
                "latency_s": state.latency_s,
                "paused": state.paused,
                "subscribers": [
                    {"address": f"{s.address[0]}:{s.address[1]}", "frames_sent": s.frames_sent}
                    for s in state.subscribers
                ],
                "counts": {k: getattr(state.counts, k) for k in _COUNT_NAMES},
            }
            return "ok state " + json.dumps(payload, separators=(",", ":")), False
        actions: dict[str, Callable[[], None]] = {
            "rate": lambda: server.set_rate(float(args[0])),
            "latency": lambda: server.set_latency(float(args[0])),
            "noise": lambda: server.set_noise(args[0], float(args[1])),
            "body-latency": lambda: server.set_body_latency(args[0], float(args[1])),
            "dropout": lambda: server.dropout(args[0], float(args[1])),
            "restore": lambda: server.restore_body(args[0]),
            "nan": lambda: server.nan_frames(args[0], int(args[1])),
            "swap": lambda: server.swap_names(args[0], args[1], int(args[2])),
            "rename": lambda: server.rename(args[0], args[1], int(args[2])),
            "pause": lambda: server.pause(True),
            "resume": lambda: server.pause(False),
        }
        actions[name]()
    except ValueError as e:
        return f"error {name}: {e}", False
    except ConfigError as e:
        return f"error {name}: {e.reason}", False
    except SimMocapError as e:
        return f"error {name}: {e}", False
    return "ok " + " ".join([name, *args]), False


def main(argv: Sequence[str] | None = None) -> int:
    """Serve a simulated mocap of circling bodies: ``python -m sim.mocap``.

    Prints ``mocap udp://HOST:PORT`` and ``ready``, then answers stdin commands one line
    each (``ok ...`` / ``error ...``): ``state`` (one JSON line), ``rate HZ``,
    ``latency S``, ``noise BODY STD_M``, ``body-latency BODY S``, ``dropout BODY S``,
    ``restore BODY``, ``nan BODY FRAMES``, ``swap A B FRAMES``, ``rename BODY NEW
    FRAMES``, ``pause``, ``resume``, ``quit``. Runs until ``quit``, SIGTERM or SIGINT.

    Returns:
        0 on a clean exit, 1 if the port cannot be bound or the loop died, 2 on a bad
        argument.
    """
    parser = argparse.ArgumentParser(prog="sim.mocap", description="Simulated mocap (FLMC/UDP).")
    parser.add_argument("--bodies", type=int, default=4, help="number of circling bodies")
    parser.add_argument("--rate", type=float, default=100.0, help="frame rate, Hz")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind")
    parser.add_argument("--port", type=int, default=0, help="UDP port (0: any)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        if not 1 <= args.bodies <= 500:
            raise ConfigError(ARGUMENTS_SOURCE, "bodies", f"must be in [1, 500], got {args.bodies}")
        server = SimMocapServer(
            circle_scene(args.bodies),
            rate_hz=args.rate,
            host=args.host,
            port=args.port,
            seed=args.seed,
        )
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    def banner() -> list[str]:
        host, port = server.address
        return [f"mocap udp://{host}:{port}"]

    return serve_process(
        server,
        functools.partial(execute_command, server),
        banner,
        name="sim-mocap-stdin",
        bind_error=f"cannot bind {args.host}:{args.port}",
    )


__all__ = [
    "BODY_FIXED",
    "FRAME_MAGIC",
    "HEADER",
    "PROTOCOL_VERSION",
    "SUBSCRIBE_MAGIC",
    "UNSUBSCRIBE_MAGIC",
    "BodySample",
    "MocapCounts",
    "MocapFrameBuilder",
    "MocapServerState",
    "SimMocapError",
    "SimMocapServer",
    "SubscriberState",
    "circle_scene",
    "crazyflie_source",
    "encode_frame",
    "execute_command",
    "main",
    "yaw_sample",
]


if __name__ == "__main__":
    sys.exit(main())
