"""A bad link, one direction of it: loss (independent or in bursts), delay, jitter, duplication and
scheduled outages.

One implementation for every place a link is made worse on purpose: the in-process radio of
`mlcs sim` (ground_station.fleets.sim.radio: delay and jitter), the UDP links of `mlcs sitl` and the
datagram relay `mlcs relay` (bridge.relay) — so "--link-loss 0.2 --link-delay 100" means the
same wherever it is given. This machine's kernel has no netem qdisc, and neither do laptops,
containers or CI runners: impairment has to live in user space.

Time is counted in steps of the caller's clock (physics steps of vehicle time for the
simulators, milliseconds of wall time for the relay), so a speed factor scales it with the
simulation. Each item's delay is uniform in delay ± jitter (never negative), so with jitter an
item may overtake an older one, as on a real network. Loss is Bernoulli per item or, with a
mean burst length > 1, the Gilbert model (a two-state Markov chain that loses every item in its
bad state), with the long-run loss rate `loss` either way. Outages lose everything sent while
they last. Every random draw is seeded; delays, loss and duplication draw from separate
generators, so adding loss does not change the delays of what gets through.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import math
import random
from dataclasses import dataclass
from typing import Generic, TypeVar

Item = TypeVar("Item")


@dataclass(frozen=True)
class Impairment:
    """What a link does to what it carries (seconds in the caller's clock; rates 0..1)."""

    loss: float = 0.0          # long-run fraction lost (outages aside)
    burst: float = 1.0         # mean length of a run of losses, items (> 1: Gilbert; 1: independent)
    delay_s: float = 0.0
    jitter_s: float = 0.0      # each item's delay uniform in delay_s ± jitter_s
    duplicate: float = 0.0     # fraction delivered twice
    outages: tuple[tuple[float, float], ...] = ()   # (start_s, duration_s): everything sent is lost

    def __post_init__(self) -> None:
        for name in ("loss", "burst", "delay_s", "jitter_s", "duplicate"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"link impairment: {name} must be finite")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link impairment: loss must be in [0, 1), got {self.loss:g}")
        if self.burst < 1.0:
            raise ValueError(f"link impairment: burst (mean run of losses) must be >= 1, got {self.burst:g}")
        if self.burst > 1.0 and self.loss > self.burst / (1.0 + self.burst):
            raise ValueError(f"link impairment: a loss of {self.loss:g} in bursts of {self.burst:g} is impossible "
                             f"(at most burst / (1 + burst) = {self.burst / (1.0 + self.burst):.3g})")
        if self.delay_s < 0.0 or self.jitter_s < 0.0:
            raise ValueError("link impairment: delay and jitter must be >= 0")
        if not 0.0 <= self.duplicate <= 1.0:
            raise ValueError(f"link impairment: duplicate must be in [0, 1], got {self.duplicate:g}")
        for start, duration in self.outages:
            if not (math.isfinite(start) and math.isfinite(duration) and start >= 0.0 and duration > 0.0):
                raise ValueError(f"link impairment: an outage needs a start >= 0 and a duration > 0, "
                                 f"got {start:g}:{duration:g}")

    @property
    def none(self) -> bool:
        return self == Impairment()

    def as_dict(self) -> dict[str, object]:
        """For run folders and reports: the conditions a link ran in (ms, fractions)."""
        return {"loss": self.loss, "burst": self.burst, "delay_ms": 1000.0 * self.delay_s,
                "jitter_ms": 1000.0 * self.jitter_s, "duplicate": self.duplicate,
                "outages_s": [list(o) for o in self.outages]}


def parse_outage(text: str) -> tuple[float, float]:
    """'START_S:DURATION_S' -> (start, duration); ValueError naming the expected form."""
    try:
        start, duration = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"link outage {text!r}: expected START_S:DURATION_S, e.g. 30:2") from None
    return start, duration


class ImpairedLine(Generic[Item]):
    """Items sent at step k arrive at step k + round((delay + jitter draw) / dt), unless lost.
    With no impairment at all every item arrives at once (`immediate`)."""

    def __init__(self, impairment: Impairment, dt: float, seed: int | str) -> None:
        self.impairment, self.dt = impairment, dt
        self.immediate = impairment.none
        self._lag = int(round(impairment.delay_s / dt))
        self._rng = random.Random(seed)                 # delays: as the delay-only line always drew them
        self._loss_rng = random.Random(f"{seed}/loss")
        self._dup_rng = random.Random(f"{seed}/duplicate")
        self._bad = False                               # the Gilbert model's state
        self._outages = [(round(s / dt), round((s + d) / dt)) for s, d in impairment.outages]
        self._queue: list[tuple[int, int, int, Item]] = []     # heap of (arrival, sent step, send order, item)
        self._order = itertools.count()    # ties keep their send order; items themselves are never compared
        self.sent = self.lost = self.lost_in_outage = self.duplicated = self.delivered = 0

    def send(self, item: Item, step: int) -> None:
        self.sent += 1
        if any(a <= step < b for a, b in self._outages):
            self.lost_in_outage += 1
            return
        if self._drops():
            self.lost += 1
            return
        self._push(item, step)
        if self.impairment.duplicate > 0.0 and self._dup_rng.random() < self.impairment.duplicate:
            self.duplicated += 1
            self._push(item, step)

    def _drops(self) -> bool:
        imp = self.impairment
        if imp.loss == 0.0:
            return False
        if imp.burst == 1.0:
            return self._loss_rng.random() < imp.loss
        # Gilbert: leave the bad state with 1/burst per item, enter it so that it holds `loss` of them
        p_leave = 1.0 / imp.burst
        p_enter = imp.loss * p_leave / (1.0 - imp.loss)
        self._bad = self._loss_rng.random() >= p_leave if self._bad else self._loss_rng.random() < p_enter
        return self._bad

    def _push(self, item: Item, step: int) -> None:
        imp = self.impairment
        if imp.jitter_s > 0.0:
            delay = max(0.0, imp.delay_s + self._rng.uniform(-imp.jitter_s, imp.jitter_s))
            lag = int(round(delay / self.dt))
        else:
            lag = self._lag
        heapq.heappush(self._queue, (step + lag, step, next(self._order), item))

    def arrived(self, step: int) -> list[tuple[int, int, Item]]:
        """(arrival step, sent step, item) of everything that has arrived by `step`, in arrival
        order (sent together: in send order); removed."""
        out = []
        while self._queue and self._queue[0][0] <= step:
            arrival, sent, _, item = heapq.heappop(self._queue)
            out.append((arrival, sent, item))
        self.delivered += len(out)
        return out

    def next_arrival(self) -> int | None:
        """The step the next item is due at (None when nothing is on its way)."""
        return self._queue[0][0] if self._queue else None

    def oldest(self) -> tuple[int, Item] | None:
        """The earliest-sent item still on its way (sent step, item)."""
        if not self._queue:
            return None
        _, sent, _, item = min(self._queue, key=lambda e: e[1:3])
        return sent, item

    def summary(self) -> str:
        """What it did, for the line a process prints when it stops."""
        imp = self.impairment
        return (f"sent {self.sent}, lost {self.lost} ({self.lost / max(self.sent, 1):.1%})"
                f"{f', lost in outages {self.lost_in_outage}' if imp.outages else ''}"
                f"{f', duplicated {self.duplicated}' if imp.duplicate else ''}"
                f", delayed {1000 * imp.delay_s:g} ± {1000 * imp.jitter_s:g} ms")


def add_arguments(p: argparse.ArgumentParser, clock: str, delay_aliases: tuple[str, ...] = (),
                  jitter_aliases: tuple[str, ...] = ()) -> None:
    """The --link-* flags, the same on every command that impairs a link; `clock` names the time
    they count in ("vehicle time", "wall time since the relay started")."""
    p.add_argument(*delay_aliases, "--link-delay", metavar="MS", type=float, default=0.0, dest="link_delay",
                   help=f"one-way delay of every message, each direction, ms of {clock}")
    p.add_argument(*jitter_aliases, "--link-jitter", metavar="MS", type=float, default=0.0, dest="link_jitter",
                   help="each message's delay varies uniformly within ±MS (so messages reorder)")
    p.add_argument("--link-loss", metavar="P", type=float, default=0.0,
                   help="fraction of messages lost, each direction (seeded)")
    p.add_argument("--link-burst", metavar="LEN", type=float, default=1.0,
                   help="mean length of a run of losses (Gilbert model; default 1: independent losses)")
    p.add_argument("--link-duplicate", metavar="P", type=float, default=0.0,
                   help="fraction of messages delivered twice")
    p.add_argument("--link-outage", metavar="START_S:DURATION_S", action="append", default=[],
                   help=f"nothing gets through from START_S for DURATION_S, s of {clock} (repeatable)")


def from_arguments(a: argparse.Namespace) -> Impairment:
    """The Impairment the --link-* flags describe; ValueError naming what is wrong."""
    return Impairment(loss=a.link_loss, burst=a.link_burst, delay_s=a.link_delay / 1000.0,
                      jitter_s=a.link_jitter / 1000.0, duplicate=a.link_duplicate,
                      outages=tuple(parse_outage(o) for o in a.link_outage))
