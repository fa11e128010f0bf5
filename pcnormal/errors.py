"""User-facing errors.

Every problem caused by the user's input (a bad file, a bad option value, a weights file for the
wrong model) is raised as a :class:`PcnormalError` whose message is one line that names the file
and the problem. The CLI prints it as ``pcnormal: error: <message>`` on stderr and exits with
status 1, without a traceback and without leaving a partial output file behind.
"""


class PcnormalError(Exception):
    """A problem the user can fix; ``str(err)`` is a single line."""


class InputError(PcnormalError):
    """An input file cannot be read or holds unusable data."""


class WeightsError(PcnormalError):
    """A weights file is missing, corrupt, or for a different model variant."""
