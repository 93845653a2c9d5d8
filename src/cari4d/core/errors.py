"""User-facing errors: one clear sentence naming the problem and the fix.

The CLI prints ``str(err)`` of these without a traceback; anything else is a bug.
"""


class Cari4dError(Exception):
    """Base class of errors whose message is meant for the user."""


class InputError(Cari4dError):
    """A problem with the user's input files (missing, corrupt, inconsistent)."""


class BackendUnavailable(Cari4dError):
    """A requested backend needs a package or model file that is not installed."""
