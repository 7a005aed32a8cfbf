"""Errors with one-line messages for the CLI."""


class DanceError(Exception):
    """Base class: the CLI prints ``str(err)`` on one line and exits non-zero."""


class TakeError(DanceError):
    """The take folder is malformed; the message names the file, camera or frame."""


class StoreError(DanceError):
    """The store cannot be used as asked (other take, other parameters, locked...)."""


class GraphError(DanceError):
    """A graph file or a stage plugin is invalid."""
