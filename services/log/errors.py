"""The one error of the day logs: every refusal of ``services.log`` is a ``McapLogError``."""


class McapLogError(RuntimeError):
    """A day log that cannot be read as asked; the message says why and what to do."""
