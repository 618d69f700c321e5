"""Stable codes for refusals: the first token of every Trigger refusal is ``[code]``.

Processes branch on the code, never on the prose after it (which may change): the aimer retries a
record refused for ``stale`` or ``moving``, a script tells ``too_few_sets`` from ``inadequate``.
"""

from __future__ import annotations

import re
from enum import Enum


class Refusal(str, Enum):
    # the aimer
    BUSY = "busy"                      # another aim or campaign runs
    IDLE = "idle"                      # nothing to cancel
    NO_JOINT_STATES = "no_joint_states"
    NO_SPOTS = "no_spots"
    NO_CLOCK = "no_clock"              # use_sim_time and no /clock yet: no time to move or record by
    FAILED = "failed"                  # an aim, acquire or campaign was tried and did not succeed
    CANCELLED = "cancelled"
    UNREACHABLE = "unreachable"        # check_campaign: the design cannot be walked from here
    # the recorder
    STALE = "stale"                    # joint states or spots older than allowed
    MOVING = "moving"                  # the arm is not still within the settle window
    WINDOW = "window"                  # not enough samples in the settle window yet
    NO_DATA = "no_data"                # no joint states or spots at all yet
    SPOT_INVALID = "spot_invalid"      # a PSD sees no spot (NaN)
    OFF_CENTRE = "off_centre"          # a spot is farther from its centre than the tolerance
    BAD_READING = "bad_reading"        # readings outside the joint limits or not finite
    BAG = "bag"                        # the bag could not be written (full disk, ...)
    # calibration_service
    TOO_FEW_SETS = "too_few_sets"
    BAD_DATA = "bad_data"              # joint sets that cannot be fitted as they are
    NOT_USABLE = "not_usable"          # solved, but not converged, not identifiable or inadequate
    NOT_SAVED = "not_saved"            # a usable result that could not be written
    INTERNAL = "internal"              # a bug: please report it

    def message(self, text: str) -> str:
        return f"[{self.value}] {text}"


# Refused by the recorder only because the arm or the data are not there yet: worth asking again.
TRANSIENT = frozenset({Refusal.STALE, Refusal.MOVING, Refusal.WINDOW, Refusal.NO_DATA})
# Refused by the recorder for the spots themselves (off centre, or a NaN in its window): worth aiming again.
SPOTS = frozenset({Refusal.OFF_CENTRE, Refusal.SPOT_INVALID})

_CODE = re.compile(r"^\[([a-z_]+)\]")


def code_of(message: str) -> Refusal | None:
    """The refusal code a message starts with, or None (an acceptance, or not one of ours)."""
    m = _CODE.match(message or "")
    if not m:
        return None
    try:
        return Refusal(m.group(1))
    except ValueError:
        return None
