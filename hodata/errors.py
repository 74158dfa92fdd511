"""The two kinds of failure hodata distinguishes.

A :class:`UsageError` is the user's to fix (bad argument, wrong path): the CLI prints
its one-line message and exits with code 2. A :class:`SampleError` concerns one sample
only: the sample is rejected with the message as its reason and the run goes on.
"""


class UsageError(Exception):
    """Bad argument, path or tree: reported on one line, exit code 2."""


class SampleError(Exception):
    """One sample cannot be converted; the message is the reject reason."""
