"""The errors of a vehicle link, and the vehicle's address that every one of them names.

An operator flying several vehicles must know which one failed, so each error carries the
vehicle's sysid and URL; `VehicleAddress` formats them (its sysid may be adopted later, from
the vehicle's first heartbeat). MAV_CMD and MAV_RESULT are quoted by name, not by number.
"""

from __future__ import annotations

from dataclasses import dataclass

from bridge.mavlink.dialect import mavlink


class LinkError(RuntimeError):
    """A link problem; the message always names the vehicle (sysid) and the URL."""

    def __init__(self, message: str, *, url: str = "", sysid: int | None = None) -> None:
        super().__init__(message)
        self.url = url
        self.sysid = sysid


class CommandError(LinkError):
    """A COMMAND_LONG the vehicle refused (`.result` is the MAV_RESULT) or never ACKed (None)."""

    def __init__(self, message: str, *, command: int, result: int | None, url: str = "",
                 sysid: int | None = None) -> None:
        super().__init__(message, url=url, sysid=sysid)
        self.command = command
        self.result = result

    @property
    def result_name(self) -> str | None:
        return None if self.result is None else result_name(self.result)


def result_name(result: int) -> str:
    """MAV_RESULT as text without its prefix, e.g. 'TEMPORARILY_REJECTED'."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"MAV_RESULT {result}"


def command_name(cmd: int) -> str:
    """MAV_CMD as short text, e.g. 'ARM_DISARM', 'NAV_TAKEOFF', 'DO_SET_MODE'."""
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    if entry is None or not entry.name:
        return f"MAV_CMD {cmd}"
    return entry.name.removeprefix("MAV_CMD_").removeprefix("COMPONENT_")


@dataclass
class VehicleAddress:
    """Where a link reaches its vehicle: the URL and the sysid (None until it is known)."""

    url: str
    sysid: int | None = None

    @property
    def name(self) -> str:
        """'vehicle N (URL)': how every message of the link names it."""
        return f"vehicle {self.sysid if self.sysid is not None else '?'} ({self.url})"

    def error(self, text: str) -> LinkError:
        """A LinkError 'vehicle N (URL): text'."""
        return LinkError(f"{self.name}: {text}", url=self.url, sysid=self.sysid)

    def command_error(self, text: str, *, command: int, result: int | None) -> CommandError:
        """A CommandError 'vehicle N (URL): text' for MAV_CMD `command`."""
        return CommandError(f"{self.name}: {text}", command=command, result=result, url=self.url,
                            sysid=self.sysid)
