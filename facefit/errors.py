"""One error type for bad input: the CLI prints its message on one line and exits with status 2."""


class FacefitError(Exception):
    """Bad input or an impossible request. The message says what is wrong and what to do."""

    exit_code = 2


def check(condition: bool, message: str) -> None:
    """Raise FacefitError(message) unless condition holds."""
    if not condition:
        raise FacefitError(message)
