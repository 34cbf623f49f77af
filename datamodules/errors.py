"""Errors the CLI reports as a message rather than a traceback."""


class DatasetNotFoundError(FileNotFoundError):
    """The configured dataset does not exist; the message says how to create one."""
