"""The one exception type a user can meet at the command line.

A `UserError` carries one clear sentence naming the thing that is wrong and the fix;
the CLI prints it without a traceback and exits with status 2.
"""


class UserError(Exception):
    """Bad input from the user (a file, a flag, a camera, a peer): one sentence, no traceback."""
