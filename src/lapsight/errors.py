"""The small exception hierarchy: configuration and I/O errors, never a missing detection.

Every error the CLI can meet is a :class:`LapsightError`; the CLI prints its message on one line
and exits with :attr:`LapsightError.exit_code`. Messages say what was wrong, where, and what to do.
"""


class LapsightError(Exception):
    """Base class of every error lapsight reports to a user."""

    exit_code: int = 1


class RigError(LapsightError):
    """A rig file that cannot be read or does not describe a valid set-up (exit code 2)."""

    exit_code = 2


class FormatError(LapsightError):
    """A truth, robot or trajectory CSV that does not follow docs/formats.md (exit code 2)."""

    exit_code = 2


class SourceError(LapsightError):
    """A video, image folder, camera or stream that cannot be opened or read."""

    exit_code = 1


class OutputError(LapsightError):
    """An output path that cannot be written."""

    exit_code = 1


class AssessmentError(LapsightError):
    """A trajectory that cannot be assessed (no rows, contradictory rows) or a bad metrics
    setting (exit code 2)."""

    exit_code = 2
