"""The robot interface: LCM channels, their rates, and the timing and safety policy
shared by ``apc station`` and ``apc controller`` (docs/robot_interface.md).

Transport is the ``lcm`` package (LCM's own Python binding).  Drake's ``DrakeLcm``
speaks the same wire protocol, but its Python ``Subscribe`` gives no control of the
subscription queue, which holds one message: measured here, a subscriber kept 1230 of
2000 messages sent in pairs 1 ms apart.  The controller needs every IMU, FT and rotor
sample, so it subscribes with ``lcm`` and a queue of :data:`QUEUE_CAPACITY` messages.
"""

from __future__ import annotations

import dataclasses as dc
import select
import time

import lcm

DEFAULT_URL = "udpm://239.241.129.92:20185?ttl=0"
"""LCM multicast group and port of the interface; ``ttl=0`` keeps every packet on this
machine (see the security note in docs/robot_interface.md before changing it)."""
QUEUE_CAPACITY = 10000
"""Messages an LCM subscription holds between two handle calls."""

IMU_CHANNEL = "APC_IMU"
MOCAP_CHANNEL = "APC_MOCAP"
FT_CHANNEL = "APC_FT"
ROTOR_STATE_CHANNEL = "APC_ROTOR_STATE"
COMMAND_CHANNEL = "APC_ROTOR_COMMAND"
STATION_STATUS_CHANNEL = "APC_STATION_STATUS"
CONTROLLER_STATUS_CHANNEL = "APC_CONTROLLER_STATUS"
SENSOR_CHANNELS = (IMU_CHANNEL, MOCAP_CHANNEL, FT_CHANNEL, ROTOR_STATE_CHANNEL)


@dc.dataclass(frozen=True)
class InterfacePolicy:
    """The timing and safety rules of both ends (s are station time unless marked
    wall-clock)."""

    command_max_age: float = 0.1
    """Station: a command whose stamp is older than this is refused as stale."""
    command_future_tolerance: float = 0.002
    """Station: a command stamped later than station time + this is refused."""
    command_timeout: float = 0.2
    """Station: with no accepted command for this long the failsafe takes over (latched
    for the rest of the run).  The clock starts when the first command is there."""
    failsafe_time_constant: float = 0.2
    """Station failsafe: thrust rates (gamma_hover - gamma) / this, within the rate
    bounds: every rotor returns to its hover thrust (open-loop hover)."""
    range_margin: float = 0.01
    """Station: a thrust rate beyond the robot's rate bounds by more than this fraction
    is refused as out of range."""
    late_after: float = 0.010
    """Controller: a sensor message arriving this much (wall-clock) later than the
    fastest message of its channel counts as late."""
    catch_up_after: float = 0.012
    """Controller: when the newest rotor-state stamp waiting is more than this (station
    time; 3 control periods) ahead of its clock, it jumps: the older messages only set
    their inputs (counted as ``skipped``), the clock moves to the newest control instant
    without the updates in between, and it computes the command for that instant from
    the newest data."""
    sensor_timeouts: tuple = ((IMU_CHANNEL, 0.05), (MOCAP_CHANNEL, 0.5), (FT_CHANNEL, 0.1),
                              (ROTOR_STATE_CHANNEL, 0.05))
    """Controller: at a control step, a channel whose last sample is older than this
    (station time) makes it send the safe command (zero thrust rates: hold the thrusts)
    instead of the NMPC's."""
    silence_timeout: float = 0.5
    """Controller (wall-clock): with no message at all for this long it sends the safe
    command every control period, stamped with the station time extrapolated from the
    last message (long enough not to mistake a station descheduled on a busy machine for
    a dead one: the station's own timeout is the first line)."""
    exit_timeout: float = 2.0
    """Controller (wall-clock): with no message for this long after the run started it
    stops (exit status 3)."""
    start_timeout: float = 300.0
    """Both (wall-clock): how long to wait for the other end before giving up."""
    status_period: float = 0.1
    """Both (wall-clock): status (heartbeat) messages."""


POLICY = InterfacePolicy()


class Bus:
    """One LCM instance with queued subscriptions; :meth:`poll` hands every waiting
    message to its handler, ``handler(channel, data, t_wall)``."""

    def __init__(self, url: str):
        try:
            self.lc = lcm.LCM(url)
        except Exception as exc:          # the binding raises RuntimeError or IOError
            raise ValueError(f"--lcm {url!r}: cannot open the LCM bus ({exc})") from None
        self.url = url
        self._subs = []

    def subscribe(self, channel: str, handler) -> None:
        sub = self.lc.subscribe(channel, lambda ch, data: handler(ch, data,
                                                                  time.perf_counter()))
        sub.set_queue_capacity(QUEUE_CAPACITY)
        self._subs.append(sub)

    def publish(self, channel: str, data: bytes) -> None:
        self.lc.publish(channel, data)

    def poll(self, timeout: float = 0.0) -> int:
        """Handle every waiting message, waiting up to ``timeout`` s (wall-clock) for
        the first one; returns how many were handled."""
        n = 0
        while True:
            ready, _, _ = select.select([self.lc.fileno()], [], [], timeout if n == 0 else 0.0)
            if not ready:
                return n
            self.lc.handle()
            n += 1

    def close(self) -> None:
        for sub in self._subs:
            self.lc.unsubscribe(sub)
        self._subs = []


def check_url(url: str) -> str:
    """Refuse an LCM URL that would leave this machine without saying so: a ``udpm``
    URL needs ``ttl=0`` (the default URL has it); ``memq://`` (one process) is allowed.
    A ``ttl`` above 0 is a deliberate choice: see docs/robot_interface.md."""
    if url.startswith("udpm://"):
        query = url.split("?", 1)[1] if "?" in url else ""
        opts = dict(p.split("=", 1) for p in query.split("&") if "=" in p)
        if opts.get("ttl", "0") != "0":
            raise ValueError(f"--lcm {url!r}: ttl={opts['ttl']} sends the robot's channels "
                             "beyond this machine; the interface has no authentication (see "
                             "docs/robot_interface.md, 'Before a network'); use ttl=0")
        if "ttl" not in opts:
            raise ValueError(f"--lcm {url!r}: give ttl=0 explicitly (LCM's default ttl is 0 "
                             "but other clients may differ), e.g. " + DEFAULT_URL)
        return url
    if url.startswith("memq://"):
        return url
    raise ValueError(f"--lcm {url!r}: expected a udpm://GROUP:PORT?ttl=0 URL")
