"""The errors mcalflow raises for what a user can cause, in one place.

:class:`McalflowError` is the base: ``mcalflow`` commands catch it and print one error
line (exit code 2), and library users can catch it to tell a bad input, option or run
directory from a bug. Each error also derives from the builtin exception a Python user
would expect (``ValueError``, ``FileNotFoundError``, ``OSError``, ``RuntimeError``,
``ConnectionError``), so ``except ValueError`` keeps working.

Every error pickles: they are raised on Dask workers and re-raised on the driver, and
Python's default exception pickling calls the constructor with ``args`` alone, which
fails (or loses attributes) for constructors that take more than the message.
"""

from __future__ import annotations


def _rebuild(cls: type, args: tuple, state: dict) -> McalflowError:
    """Recreate an error from its class, ``args`` and attributes (see ``__reduce__``)."""
    err = cls.__new__(cls)
    Exception.__init__(err, *args)
    err.__dict__.update(state)
    return err


class McalflowError(Exception):
    """Base of every error a user can cause (bad input, option, cut, run directory)."""

    def __reduce__(self):
        return _rebuild, (type(self), self.args, dict(self.__dict__))


class McalflowValueError(McalflowError, ValueError):
    """A value that is not allowed; carries the value and what is allowed.

    Parameters
    ----------
    message : str
    value : object, optional
        The offending value (added to the message).
    allowed : object, optional
        What would have been accepted (added to the message).
    """

    def __init__(self, message: str, value=None, allowed=None):
        self.value = value
        self.allowed = allowed
        full = message
        if value is not None:
            full += f" (got {value!r}"
            full += f"; allowed {allowed!r})" if allowed is not None else ")"
        super().__init__(full)


class StampError(McalflowValueError):
    """Bad stamp input (shapes, dtypes, or with ``strict`` a bad object)."""


class CutError(McalflowValueError):
    """A cut expression that cannot be parsed, is not allowed, or names unknown columns.

    Parameters
    ----------
    message : str
    cut : str
        The offending cut expression.
    token : str, optional
        The bad token or sub-expression.
    allowed : list of str, optional
        The allowed names, for unknown-name errors.
    """

    def __init__(self, message: str, cut: str, token: str | None = None, allowed=None):
        McalflowError.__init__(self, message)
        self.cut = cut
        self.token = token
        self.value = token
        self.allowed = None if allowed is None else list(allowed)


class InputError(McalflowError, ValueError):
    """An input file or store is unusable; the message names the file and the problem."""


class InputNotFoundError(McalflowError, FileNotFoundError):
    """An input (file, glob, store, shared data file, run directory) does not exist."""


class MEDSError(InputError):
    """A MEDS file is malformed, truncated, unreadable or lacks a required extension, or
    its ``object_data`` (``box_size``, ``start_row``, PSF sizes, Jacobians) disagrees
    with its pixels for most objects."""


class ZarrStoreError(InputError):
    """A Zarr stamp store lacks a required variable or is malformed."""


class RunError(McalflowError, ValueError):
    """A run that cannot go ahead as asked: a run directory of another run, a changed
    input, inconsistent run options."""


class RunLockedError(McalflowError, RuntimeError):
    """Another process holds the run directory; the message names it."""


class RunIncompleteError(McalflowError, RuntimeError):
    """A run directory whose catalog is not complete (``summarize`` before the run ends)."""


class OutputDirError(McalflowError, OSError):
    """The output directory cannot be created or written."""


class ClusterError(McalflowError):
    """A cluster setting that cannot work; its message is one line, for the CLI."""


class ClusterConfigError(ClusterError, ValueError):
    """Inconsistent or incomplete cluster options (workers, TLS files, addresses)."""


class SchedulerUnreachableError(ClusterError, ConnectionError):
    """No Dask scheduler answered at an address within the connect timeout.

    Parameters
    ----------
    address : str
        The scheduler address tried.
    reason : str
        What the connection attempt reported.
    """

    def __init__(self, address: str, reason: str):
        super().__init__(f"cannot reach the Dask scheduler at {address} ({reason})")
        self.address = address
        self.reason = reason


class DashboardError(McalflowError, RuntimeError):
    """The dashboard cannot be served (Panel missing, address in use); one line."""


class SharedDataMissing(InputNotFoundError):
    """A shared data file is absent; the message says where it was looked for."""


#: one error line, exit code 2, no traceback, in every command: what a user can cause
#: (bad inputs, options, cuts, run directories: :class:`McalflowError`) and what the
#: system refuses (OSError: permissions, a full disk). Anything else is a bug and shows
#: its traceback.
USER_ERRORS = (McalflowError, OSError)
