"""The one error type of the adapters: a message that cannot be converted."""


class MessageError(ValueError):
    """A malformed or unsupported message; the text says which field is wrong and how."""


class PartlyUsedMessage(MessageError):
    """A message of several parts, some used and some refused (a /tf_static with one bad
    transform: the others are stored, as tf2 stores them). The text names the refused parts;
    ``decided`` holds what taking the used ones decided (the live loop's sets)."""

    def __init__(self, text: str, decided: list) -> None:
        super().__init__(text)
        self.decided = decided
