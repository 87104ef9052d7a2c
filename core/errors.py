"""The one exception type for user mistakes.

Anything a user can cause (a missing file, a wrong shape, a damaged asset) raises
`NeuvolError` with a single line that names the file and the problem. The CLI turns it into
exit status 2 without a traceback; the Blender add-on shows it as an operator error. Bugs stay
ordinary exceptions so they keep their tracebacks.
"""


class NeuvolError(Exception):
    """A user-facing error: the message is one line and names what is wrong."""
