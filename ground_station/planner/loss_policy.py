"""What a mission does when it loses vehicles: `on_link_loss` (wait for a link) and `on_loss`
(go on without the vehicle). docs/design.md §10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LOSS_POLICIES = ("land", "reshape", "spare")
"""`on_loss`: "land" (everyone lands, the default and with three vehicles the only one),
"reshape" (the others fly on, one robot of the formation fewer: planner.reshape), "spare" (a
spare vehicle takes the lost one's place)."""


MAX_LINK_LOSS_WAIT_S = 120.0
"""The longest `on_link_loss = "wait:S"` a mission may ask for: everyone hovers meanwhile."""


@dataclass(frozen=True)
class LinkLossPolicy:
    """What the flight does when a vehicle's link is lost in the mission phase: "land" (everyone,
    the lost vehicle too once heard again) or "wait" (hold everyone up to wait_s of vehicle time;
    when the link returns, re-assemble on q_d(now) and resume). docs/design.md §10."""

    action: str = "land"
    wait_s: float = 0.0

    def __str__(self) -> str:
        return "land" if self.action == "land" else f"wait:{self.wait_s:g}"

    @classmethod
    def parse(cls, text: str) -> "LinkLossPolicy":
        """"land" or "wait:S" (0 < S <= MAX_LINK_LOSS_WAIT_S); ValueError saying what is allowed."""
        if text == "land":
            return cls()
        head, _, tail = text.partition(":")
        try:
            wait_s = float(tail) if head == "wait" else math.nan
        except ValueError:
            wait_s = math.nan
        if not 0.0 < wait_s <= MAX_LINK_LOSS_WAIT_S:
            raise ValueError(f'expected "land" or "wait:S" with 0 < S <= {MAX_LINK_LOSS_WAIT_S:g} seconds, '
                             f"got {text!r}")
        return cls("wait", wait_s)
