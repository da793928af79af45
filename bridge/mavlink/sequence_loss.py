"""How many of a vehicle's messages a link lost, from the gaps in their MAVLink sequence numbers.

Each component numbers its messages 0..255, wrapping. A number further on than the next is a gap
of that many messages, counted as lost; a number up to REORDER behind the newest is a message
that arrived late (a radio's jitter lets one overtake another) and, if it was counted as lost,
it no longer is: at 100 ± 20 ms of jitter a 50 Hz stream is reordered all the time, and counting
each overtaken message as lost made a 20 % loss look far worse. A repeated one counts for nothing.
"""

from __future__ import annotations

from collections import deque

REORDER = 128     # a sequence number this far "ahead" is an old message arriving late


class _Component:
    """One component's newest number, its count unwrapped, and the unwrapped numbers still missing
    among the last REORDER (in increasing order)."""

    __slots__ = ("seq", "count", "missing")

    def __init__(self, seq: int) -> None:
        self.seq, self.count, self.missing = seq, 0, deque()


class SequenceLoss:
    """`note(component, seq)` for every message received; `received` and `missed` so far."""

    def __init__(self) -> None:
        self._components: dict[int, _Component] = {}
        self.received = 0
        self.missed = 0

    def note(self, component: int, seq: int) -> None:
        self.received += 1
        c = self._components.get(component)
        if c is None:
            self._components[component] = _Component(seq)
            return
        gap = (seq - c.seq - 1) & 0xFF
        if gap < REORDER:                               # newer: the numbers skipped are missing
            c.missing.extend(range(c.count + 1, c.count + 1 + gap))
            c.count += gap + 1
            c.seq = seq
            self.missed += gap
            while c.missing and c.missing[0] <= c.count - REORDER:
                c.missing.popleft()                     # too old to come now: lost for good
            return
        late = c.count - ((c.seq - seq) & 0xFF)         # behind the newest (or the newest again)
        if late in c.missing:
            c.missing.remove(late)
            self.missed -= 1
