"""The one error type that the CLI turns into a single line and a non-zero exit."""


from slotmim_core.errors import UserError


class SlotMIMError(UserError):
    """A problem with the user's input (path, preset, flag); the message names what and how to fix it."""
