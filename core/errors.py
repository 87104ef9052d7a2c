"""The exception types: one for user mistakes, and the backend failures a fallback may handle.

Anything a user can cause (a missing file, a wrong shape, a damaged asset) raises
`NeuvolError` with a single line that names the file and the problem. The CLI turns it into
exit status 2 without a traceback; the Blender add-on shows it as an operator error. Bugs stay
ordinary exceptions so they keep their tracebacks.

A GPU path can fail in ways that are nobody's mistake (no driver, a kernel the compiler
rejects, a driver error at launch, a fault the emulated device found): those are
`BackendError`s, and only those make `device="auto"` fall back to the CPU (core/backends);
a Python bug in the GPU path is never silently papered over by the CPU.
"""


class NeuvolError(Exception):
    """A user-facing error: the message is one line and names what is wrong."""


class BackendError(NeuvolError):
    """A GPU backend cannot do what was asked; str() is the one-line reason."""


class BackendUnavailable(BackendError):
    """The backend is not there: no cuda-python, no driver, no GPU, no C++ compiler."""


class KernelCompileError(BackendError):
    """The compiler rejected a kernel; `log` holds its full output."""

    def __init__(self, message: str, log: str):
        super().__init__(message)
        self.log = log


class DriverError(BackendError):
    """A CUDA driver call failed (out of memory, a launch error, ...)."""

    def __init__(self, call: str, code: str, message: str):
        super().__init__(f"{call}: {message} ({code})")
        self.call, self.code = call, code


class EmulatorFault(BackendError):
    """The emulated device stopped a launch: what the hardware would punish (a partial-warp
    collective, shared memory out of bounds or misaligned, unwritten shared memory read), with
    the kernel, the thread and the source line."""
