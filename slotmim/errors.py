"""The one error type that the CLI turns into a single line and a non-zero exit."""


class SlotMIMError(Exception):
    """A problem with the user's input (path, preset, flag); the message names what and how to fix it."""
