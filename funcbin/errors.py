"""The one exception type that means "the user's input is wrong".

Raise ``UserError("path/to/file: what is wrong; what to do")``; the CLI prints it as
one line and exits with code 2. Everything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """Bad input: the message names the file or key and says what to do."""
