"""Errors that are the user's to fix: the CLI prints them as one line and exits with 2."""


class UserInputError(Exception):
    """Bad input: the message names the problem and what to do about it."""


class DeviceUnavailable(Exception):
    """A device could not be reached or did not answer before (or outside) a run: nothing
    moved and nothing was recorded; the message names the device and what to check."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C, so that it takes every exit path
    Ctrl-C takes (the table stopped, the run recorded aborted)."""


class StoreWriteError(UserInputError):
    """The run store stopped taking a run's records (disk full, I/O error): the run was
    stopped and recorded failed where the store still could be written.  A UserInputError
    because the user has to act (free space) and every caller already shows those as one
    line; the CLI exits with 1 for it, as for any failed run."""


class LabUnreachable(Exception):
    """The lab store (PostgreSQL) could not be reached or did not answer in time: exit 4,
    one line; nothing was lost (the bench's journal keeps everything, the next sync
    resumes)."""


class LabConflict(Exception):
    """The lab store holds a row that differs from the bench's (a copied store, an edited
    lab row) or a run whose chain or seal does not verify there: the sync stops, exit 1,
    naming the table and key; nothing is ever overwritten."""
