"""The ground station's user-facing errors and the exit codes they map to, for every console
script built on it (``qball-gcs``, ``qball-paper-flight``): 0 done, 1 a failure the user did
not cause (:class:`GcsError`: no answer, a refusal, a file that cannot be written), 2 bad
usage or an input that cannot be used (:class:`InputError` and the command's own usage
errors), 130 interrupted. Each error prints one line, ``PROG: error: ...``."""
from __future__ import annotations

import sys
from typing import Callable

__all__ = ["GcsError", "InputError", "print_error", "run_command"]


class GcsError(Exception):
    """A user-facing failure with a one-line message (the CLI prints it, exit code 1)."""


class InputError(GcsError):
    """An input file or value cannot be used (the CLI exits with code 2, as for bad usage)."""


def print_error(prog: str, msg: str) -> None:
    print(f"{prog}: error: {msg}", file=sys.stderr)


def run_command(prog: str, body: Callable[[], int],
                usage_errors: tuple[type[BaseException], ...] = ()) -> int:
    """``body()``'s exit code, or the exit code of the error it raised (the module doc), its
    message printed as one line. ``usage_errors``: the command's own bad-usage exceptions."""
    try:
        return body()
    except (InputError, *usage_errors) as exc:
        print_error(prog, str(exc))
        return 2
    except GcsError as exc:
        print_error(prog, str(exc))
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except OSError as exc:  # an output file or directory that cannot be written
        print_error(prog, f"{getattr(exc, 'filename', None) or ''}: "
                          f"{exc.strerror or exc}".lstrip(": "))
        return 1
