"""Our own exceptions.

Every message is one line a user can act on. They are caught once, at the
edge (the CLI, a service callback); nothing in between turns them into
tracebacks or into partial results.
"""


class CalibError(Exception):
    """Base class of every error this package raises on purpose."""

    exit_code = 1


class InputError(CalibError):
    """The user's input is unusable: a file, a value, a count, a name."""

    exit_code = 2


class ModelError(InputError):
    """A robot model or cell configuration file is missing or invalid."""


class BagError(InputError):
    """A bag is missing, corrupt, empty or holds the wrong messages."""


class DataError(InputError):
    """Joint sets that cannot be used: too few, wrong shape, non-finite."""


class IdentificationError(CalibError):
    """The solver could not produce a trustworthy result."""

    exit_code = 3


class KinematicsError(CalibError):
    """No inverse-kinematics solution, or a pose outside the joint limits."""


class AimingError(CalibError):
    """The visual servo refused or failed: spots lost, a joint limit ahead, no convergence."""


def one_line(exc: BaseException) -> str:
    """An exception's text on one line (YAML, sqlite and serial errors can span several), at most 300 chars."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def printable(text: str) -> str:
    """``text`` with control characters (terminal escape sequences, newlines) shown escaped, e.g. ``\\x1b``."""
    return "".join(c if c.isprintable() else (f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}")
                   for c in str(text))


class DependencyError(CalibError):
    """An installed library is not one this package works with (e.g. a rosbags outside the tested range)."""
