"""What a vehicle link saw and did, counted by each of its parts, for the operator and tests."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LinkStats:
    """What the link saw and did, for the operator and tests."""

    rx_messages: int = 0          # from our vehicle
    rx_other: int = 0             # from other systems on the same link (ignored)
    rx_bad: int = 0               # corrupt frames, bad CRC
    unsigned_dropped: int = 0     # signing on: unsigned or badly signed frames dropped
    listener_errors: int = 0      # exceptions raised by listeners or wait predicates
    read_errors: int = 0          # exceptions from the connection itself
    tx_messages: int = 0
    commands_sent: int = 0
    commands_retried: int = 0
    modes_seen_not_acked: int = 0  # DO_SET_MODE never ACKed, its mode in a heartbeat since (set_mode)
    setpoints_resent: int = 0     # by the keep-alive
