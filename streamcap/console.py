"""How every streamcap command and tool ends (the README's "How commands end"):

- a failure prints one line `<prog>: error: <reason>` on stderr and exits 1 (`--debug`: the traceback);
- Ctrl-C exits 130 and SIGTERM 143, after the command's `with` blocks have closed its files;
- a reader that closes stdout early (`| head`) ends the command quietly, exit 141 (as SIGPIPE would).

And how a command starts: `pause_gc()` / `resume_gc()` keep the garbage collector out of its start-up.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence

EXIT_FAILURE = 1
EXIT_SIGPIPE = 128 + signal.SIGPIPE


_gc_paused = False


def pause_gc() -> None:
    """No garbage collection until `resume_gc()`. A command's start-up (torch, scipy, numba, the
    body model) makes ~300k long-lived objects and little garbage (~9k objects); the collector's
    passes over them were 15 % of a warm `streamcap demo` start-up (0.86 s CPU; docs/STARTUP.md)."""
    global _gc_paused
    if gc.isenabled():
        gc.disable()
        _gc_paused = True


def resume_gc() -> None:
    """Start-up is over (or it compiles, which makes garbage): what it built is moved out of the
    collector's way for good (`gc.freeze`, so later full passes do not scan it either) and
    collection resumes. Does nothing unless `pause_gc()` paused it."""
    global _gc_paused
    if _gc_paused:
        _gc_paused = False
        gc.freeze()
        gc.enable()


def exit_code_for_signal(signum: int) -> int:
    """The shell's code for a command ended by `signum` (SIGINT 130, SIGTERM 143)."""
    return 128 + int(signum)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt, so that open files and Zenoh
    sessions are closed by the `with` blocks it unwinds (no `except Exception` swallows it)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def one_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def run_guarded(prog: str, body: Callable[[], int | None], debug: bool = False) -> int:
    """body()'s exit code (None: 0) under the contract above; prog names the command in messages."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        code = body()
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return int(code or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return exit_code_for_signal(signal.SIGINT)
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        return exit_code_for_signal(signal.SIGTERM)
    except BrokenPipeError:
        # the reader is gone: point stdout at /dev/null so the interpreter's final flush is quiet
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_SIGPIPE
    except Exception as e:
        if debug:
            raise
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def run_tool(prog: str, main: Callable[[], int | None], argv: Sequence[str] | None = None) -> int:
    """A tool's `if __name__ == "__main__"`: `--debug` anywhere on its command line is taken out
    (the tool's own parser never sees it) and shows tracebacks; main() parses sys.argv."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    sys.argv[1:] = [a for a in argv if a != "--debug"]
    return run_guarded(prog, main, debug)
