"""Simulated vehicles on UDP sockets: one link per vehicle with the faults injected on it,
and the loop that serves them (the simulated MAVLink fleet's and the Crazyflies').

A :class:`UdpLink` is one vehicle's socket on 127.0.0.1 and what the tests do to it: cut
it (nothing in or out, both ways) and lose a fraction of what it sends. A
:class:`VehicleServer` is the :class:`~sim.loop.SimLoop` of N such vehicles: it binds
``base_port + i`` (or an ephemeral port each), steps every vehicle on one
:class:`~sim.loop.FixedStep` schedule, reads each socket as it becomes readable, and
sends what each vehicle has to send after every datagram and every turn. A simulator
says how a vehicle is built and what it does with a datagram; the faults are the
server's, by vehicle key (a MAVLink sysid, a Crazyflie name).
"""

from __future__ import annotations

import abc
import math
import random
import socket
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from groundstation.errors import ConfigError
from sim.loop import FixedStep, SimLoop

__all__ = [
    "MAX_DATAGRAMS_PER_WAKE",
    "Address",
    "LinkCounts",
    "SimulatedVehicle",
    "UdpLink",
    "VehicleServer",
]

ARGUMENTS_SOURCE = "<arguments>"
MAX_DATAGRAMS_PER_WAKE = 256
"""The most datagrams read from one socket in one turn (the others wait their turn)."""

Address = tuple[str, int]


class SimulatedVehicle(Protocol):
    """What a :class:`VehicleServer` needs of a vehicle: a fixed step and an outbox."""

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s`` seconds."""
        ...

    def pop_outgoing(self) -> list[bytes]:
        """Take the datagrams it has to send."""
        ...


V = TypeVar("V", bound=SimulatedVehicle)
K = TypeVar("K", bound=Hashable)


@dataclass(frozen=True, slots=True)
class LinkCounts:
    """What one vehicle's UDP endpoint did.

    Attributes:
        datagrams_in: Datagrams received (also those dropped while cut).
        datagrams_out: Datagrams sent (to the peer and the fixed outputs).
        dropped_while_cut: Datagrams dropped in either direction while cut.
        socket_errors: Failed sends or receives (e.g. ICMP port unreachable).
        dropped_by_loss: Outgoing datagrams dropped by the packet-loss fault.
    """

    datagrams_in: int = 0
    datagrams_out: int = 0
    dropped_while_cut: int = 0
    socket_errors: int = 0
    dropped_by_loss: int = 0


_LINK_NAMES: tuple[str, ...] = tuple(LinkCounts.__dataclass_fields__)


class UdpLink(Generic[V]):
    """One simulated vehicle's UDP socket and the faults injected on it (loop thread only).

    It sends to the peer (set by the simulator, e.g. the last sender it accepted) and to
    its fixed outputs.

    Args:
        vehicle: The vehicle behind it.
        sock: Its bound, non-blocking socket (the link closes it).
        rng: Draws the packet losses (may be shared by the links of one server).
        outputs: Fixed addresses every datagram also goes to.
    """

    def __init__(
        self,
        vehicle: V,
        sock: socket.socket,
        *,
        rng: random.Random,
        outputs: tuple[Address, ...] = (),
    ) -> None:
        self.vehicle = vehicle
        self.sock = sock
        self.outputs = outputs
        self.peer: Address | None = None
        self.cut = False
        """Drop everything, both ways (a lost link)."""
        self.loss = 0.0
        """Probability that each outgoing datagram is lost."""
        self._rng = rng
        self._counts = dict.fromkeys(_LINK_NAMES, 0)

    @property
    def port(self) -> int:
        """Its local UDP port."""
        return int(self.sock.getsockname()[1])

    def counts(self) -> LinkCounts:
        """Its counters now."""
        return LinkCounts(**self._counts)

    def receive(self, deliver: Callable[[bytes, Address], None], max_bytes: int) -> None:
        """Read what is waiting (up to :data:`MAX_DATAGRAMS_PER_WAKE`), dropping it while
        cut, and hand each datagram and its sender to ``deliver``."""
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, address = self.sock.recvfrom(max_bytes)
            except BlockingIOError:
                return
            except OSError:
                self._counts["socket_errors"] += 1
                continue
            self._counts["datagrams_in"] += 1
            if self.cut:
                self._counts["dropped_while_cut"] += 1
                continue
            deliver(data, (address[0], address[1]))

    def send_to(self, data: bytes, address: Address) -> None:
        """Send one datagram to ``address`` (a reply to its sender; no fault applies)."""
        try:
            self.sock.sendto(data, address)
            self._counts["datagrams_out"] += 1
        except OSError:
            self._counts["socket_errors"] += 1

    def send(self, datagrams: Sequence[bytes]) -> None:
        """Send ``datagrams`` to the peer and the fixed outputs: none while cut, and each
        lost with probability :attr:`loss`."""
        if not datagrams:
            return
        if self.cut:
            self._counts["dropped_while_cut"] += len(datagrams)
            return
        destinations = ([self.peer] if self.peer is not None else []) + [
            out for out in self.outputs if out != self.peer
        ]
        if not destinations:
            return
        for data in datagrams:
            if self.loss and self._rng.random() < self.loss:
                self._counts["dropped_by_loss"] += 1
                continue
            for address in destinations:
                self.send_to(data, address)

    def close(self) -> None:
        """Close its socket."""
        self.sock.close()


def check_base_port(base_port: int, count: int) -> None:
    """Raise :class:`ConfigError` unless ``count`` ports from ``base_port`` fit (0: any)."""
    if isinstance(base_port, bool) or not isinstance(base_port, int):
        raise ConfigError(ARGUMENTS_SOURCE, "base_port", "must be an integer")
    if base_port != 0 and not 1024 <= base_port <= 65535 - count + 1:
        raise ConfigError(ARGUMENTS_SOURCE, "base_port", f"out of range: {base_port}")


class VehicleServer(SimLoop, Generic[K, V]):
    """N simulated vehicles, each on its own UDP link on 127.0.0.1, one loop thread.

    Vehicle i binds 127.0.0.1:(base_port + i) (an ephemeral port each if base_port is
    0). A subclass builds the vehicles (:meth:`_new_vehicle`) and hands them what
    arrives (:meth:`_deliver`). Every public method is safe to call from any thread.

    Args:
        keys: One key per vehicle (distinct): how the faults name it.
        key_name: What a :class:`ConfigError` for an unknown key names (``"sysid"``).
        base_port: First UDP port, or 0 for ephemeral ports.
        outputs: Fixed output addresses: none, one shared by every vehicle, or one
            per vehicle (in the order of ``keys``).
        physics_rate_hz: Rate of the physics step, Hz (positive; checked by the caller).
        max_datagram_bytes: The largest datagram read whole.
        seed: Seed of the packet-loss generator.
        error: The simulator's error type.
        name: What the messages call the server.
        thread_name: The loop thread's name.
        clock: Monotonic clock in seconds that paces the loop.

    Raises:
        ConfigError: On a bad port or a wrong number of outputs.
    """

    def __init__(
        self,
        keys: Sequence[K],
        *,
        key_name: str,
        base_port: int,
        outputs: Sequence[Address] = (),
        physics_rate_hz: float,
        max_datagram_bytes: int,
        seed: int,
        error: type[Exception],
        name: str,
        thread_name: str,
        clock: Callable[[], float],
    ) -> None:
        check_base_port(base_port, len(keys))
        if len(outputs) not in (0, 1, len(keys)):
            raise ConfigError(
                ARGUMENTS_SOURCE, "out", f"give 0, 1 or {len(keys)} outputs, got {len(outputs)}"
            )
        super().__init__(error=error, name=name, thread_name=thread_name, clock=clock)
        self._keys = tuple(keys)
        self._key_name = key_name
        self._base_port = base_port
        self._outputs = tuple((str(h), int(p)) for h, p in outputs)
        self._dt_s = 1.0 / physics_rate_hz
        self._max_datagram_bytes = max_datagram_bytes
        self._rng = random.Random(seed)
        self._schedule = FixedStep(self._dt_s, 0.0)
        self._links: tuple[UdpLink[V], ...] = ()
        self._by_key: dict[K, UdpLink[V]] = {}

    # ------------------------------------------------------------------ faults

    def cut(self, vehicle: K) -> None:
        """Drop all traffic of ``vehicle`` both ways (link loss)."""
        link = self._link(vehicle)
        self._call(lambda: setattr(link, "cut", True))

    def restore(self, vehicle: K) -> None:
        """Undo :meth:`cut`."""
        link = self._link(vehicle)
        self._call(lambda: setattr(link, "cut", False))

    def set_packet_loss(self, vehicle: K, fraction: float) -> None:
        """Drop each outgoing datagram of ``vehicle`` with probability ``fraction``."""
        value = float(fraction)
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise ConfigError(ARGUMENTS_SOURCE, "loss", f"must be in [0, 1], got {fraction!r}")
        link = self._link(vehicle)
        self._call(lambda: setattr(link, "loss", value))

    # ------------------------------------------------------------------ the subclass's part

    @abc.abstractmethod
    def _new_vehicle(self, index: int) -> V:
        """Build vehicle ``index`` (in the order of the keys), when the server opens."""

    @abc.abstractmethod
    def _deliver(self, link: UdpLink[V], data: bytes, sender: Address) -> None:
        """Hand one datagram from ``sender`` to ``link.vehicle`` (set the peer, reply)."""

    # ------------------------------------------------------------------ internals

    def _link(self, vehicle: K) -> UdpLink[V]:
        link = self._by_key.get(vehicle)
        if link is None:
            known = sorted(self._by_key) or list(self._keys)  # type: ignore[type-var]
            raise ConfigError(
                ARGUMENTS_SOURCE, self._key_name, f"no vehicle {vehicle!r} (have {known})"
            )
        return link

    def _open(self) -> None:
        links: list[UdpLink[V]] = []
        try:
            for i in range(len(self._keys)):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                outputs = self._outputs if len(self._outputs) == 1 else self._outputs[i : i + 1]
                links.append(UdpLink(self._new_vehicle(i), sock, rng=self._rng, outputs=outputs))
                sock.bind(("127.0.0.1", 0 if self._base_port == 0 else self._base_port + i))
                sock.setblocking(False)
        except OSError:
            for link in links:
                link.close()
            raise
        self._links = tuple(links)
        self._by_key = dict(zip(self._keys, links, strict=True))
        self._schedule = FixedStep(self._dt_s, self._clock())
        self._publish()

    def _close(self) -> None:
        for link in self._links:
            link.close()

    def _readers(self) -> Mapping[int, Callable[[], None]]:
        return {link.sock.fileno(): self._reader(link) for link in self._links}

    def _reader(self, link: UdpLink[V]) -> Callable[[], None]:
        def deliver(data: bytes, sender: Address) -> None:
            self._deliver(link, data, sender)
            link.send(link.vehicle.pop_outgoing())

        return lambda: link.receive(deliver, self._max_datagram_bytes)

    def _timeout_s(self, now_s: float) -> float:
        return self._schedule.wait_s(now_s)

    def _tick(self, now_s: float) -> None:
        steps = self._schedule.due(now_s)
        for _ in range(steps):
            for link in self._links:
                link.vehicle.step(self._dt_s)
        for link in self._links:
            link.send(link.vehicle.pop_outgoing())
        if steps:
            self._publish()
