"""The one error type of the adapters: a message that cannot be converted."""


class MessageError(ValueError):
    """A malformed or unsupported message; the text says which field is wrong and how."""
