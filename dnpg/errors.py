"""User-facing errors: one clear line, exit code 2, never a traceback."""


class UserError(Exception):
    """Bad input from the user (scenario file, CLI argument, run directory)."""

    exit_code = 2
