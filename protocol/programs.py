"""What every program's command line shares, host's and the emulator's alike (neither imports the
other; both import protocol): the exit-code list that ends every --help, --version, the duration
options and the old spellings kept for a release.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import traceback
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version

from protocol.errors import RazorError

# one paragraph, no hyphens: each program's formatter wraps it as it wraps the rest of its help
EXIT_CODES = ("Exit codes: 0 done; 1 an error during the run (what was written so far is kept, and "
              "says why); 2 bad input (one line says what is wrong, before any work); 130 / 143 "
              "interrupted by SIGINT / SIGTERM (a program that runs until it is stopped ends with 0 then).")

MAX_DURATION_S = 2**63 * 1e-6  # what the board's 64-bit clock of microseconds counts (292,000 years)
UNITS = (("hours", 3600.0), ("minutes", 60.0), ("seconds", 1.0))


def package_version() -> str:
    try:
        return version("razor-toolkit")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def add_common(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """ap with --version and the shared exit-code list at the end of its help."""
    ap.epilog = f"{ap.epilog}\n\n{EXIT_CODES}" if ap.epilog else EXIT_CODES
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    return ap


def usage_requiring(ap: argparse.ArgumentParser, shown: str) -> None:
    """ap's usage line with shown (an argument as the usage writes it, '--scenario SCENARIO') as
    required: for an argument argparse cannot require itself (one of a required group, a positional
    a list option before it may take), checked by the program."""
    ap.usage = ap.format_usage().removeprefix("usage: ").replace(f"[{shown}]", shown, 1)


class Deprecated(argparse.Action):
    """An old spelling, kept for a release: stores into the new option's dest and says once, on
    stderr, what to use instead (``use``)."""

    def __init__(self, option_strings, dest, use: str, **kwargs):
        self.use = use
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        deprecated(parser.prog, option_string, self.use)
        setattr(namespace, self.dest, values)


def deprecated(prog: str, old: str, use: str) -> None:
    note(prog, f"{old} is deprecated and will be removed in the next release; use {use}")


def note(prog: str, text: str) -> None:
    """A program's note on stderr: something the user may want to know; the run goes on."""
    print(f"{prog}: note: {text}", file=sys.stderr)


def warning(prog: str, text: str) -> None:
    """A program's warning on stderr: something is likely not what the user meant; the run goes on."""
    print(f"{prog}: warning: {text}", file=sys.stderr)


def add_duration(ap: argparse.ArgumentParser, what: str, deprecated_seconds: str | None = None):
    """--hours H, --minutes M and --seconds S (one of them), each help 'what' in its unit;
    deprecated_seconds: an old spelling of --seconds. The group, to which more may be added."""
    group = ap.add_mutually_exclusive_group()
    for name, _ in UNITS:
        group.add_argument(f"--{name}", type=float, metavar=name[0].upper(), help=f"{what} ({name})")
    if deprecated_seconds:
        group.add_argument(deprecated_seconds, dest="seconds", type=float, action=Deprecated, use="--seconds")
    return group


def duration_of(args) -> float | None:
    """The duration --hours, --minutes or --seconds gives, in seconds (None: none given);
    RazorError unless it is positive and within what the board's clock counts."""
    for name, unit in UNITS:
        value = getattr(args, name)
        if value is not None:
            if not value > 0:
                raise RazorError(f"--{name} {value:g}: the duration must be positive")
            if not value * unit <= MAX_DURATION_S:
                raise RazorError(f"--{name} {value:g}: the duration must be finite, within what the "
                                 f"board's 64-bit clock counts ({MAX_DURATION_S / unit:.3g} {name})")
            return value * unit
    return None


# the emulator's scenarios (firmware_emu.motion.SCENARIOS, which tests/test_emu_cli.py checks this
# against), for the host programs' --scenario: host never imports firmware_emu
SCENARIO_NAMES = ("stationary", "thesis", "heading-wrap", "vehicle", "cart", "handheld", "weaving", "curves",
                  "turntable")


def modules_loaded() -> None:
    """The program's modules are loaded: their objects live as long as the process, and the garbage
    collector leaves them out of its walks from now on (``gc.freeze``), which every full collection
    of a long run (numba's, scipy's and matplotlib's objects by the hundred thousand) would repeat.
    Objects freed by their reference counts go as before."""
    gc.freeze()


def run_to_end(prog: str, main: Callable[[], int]) -> None:
    """A program that ends once its work is written: main, then ``end_now`` with its code; stopped
    by SIGINT (Ctrl-C) on the way, one line and 130 rather than a traceback (what it wrote so far
    is whole: each output file is replaced atomically)."""
    try:
        code = main()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted by SIGINT", file=sys.stderr)
        code = 130
    end_now(code)


def end_now(code: int) -> None:
    """End the process at once with code, its output flushed: for a program whose work is all
    written (files closed, children ended, its last line said), whose interpreter's teardown
    (numba's and LLVM's modules: most of a second) a caller would wait through, or whose library's
    exit handler could wait for a peer that is gone. No atexit handler runs."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def beside(job: Callable[[], None]) -> Callable[[], None]:
    """job started in a forked copy of this process, on the other core while this one goes on (a
    program's figures, each drawn by matplotlib in Python: one process draws one at a time); the
    function returned waits for it, and raises RazorError with the copy's one line if job failed
    (RazorError or OSError; any other exception's traceback goes to stderr first), or
    KeyboardInterrupt if SIGINT stopped it. Only on Linux: elsewhere job runs here and now
    (Windows has no fork, and macOS's system libraries, its BLAS among them, are not safe in a
    copy forked without exec). The copy shares this process's memory until either writes a page;
    it ends as ``end_now`` ends a program."""
    if not sys.platform.startswith("linux"):
        job()
        return lambda: None
    sys.stdout.flush()
    sys.stderr.flush()
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the copy
        os.close(read)
        code = 0
        try:
            job()
        except (RazorError, OSError) as exc:
            os.write(write, str(exc).encode())
            code = 1
        except KeyboardInterrupt:  # (the parent has it too, and says so)
            code = 130
        except BaseException as exc:  # a defect: its traceback, then the line the parent raises
            traceback.print_exc()
            os.write(write, f"the process beside this one failed: {type(exc).__name__}".encode())
            code = 1
        end_now(code)
    os.close(write)

    def wait() -> None:
        with os.fdopen(read, "rb") as pipe:
            said = pipe.read().decode(errors="replace")
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        if code == 130:
            raise KeyboardInterrupt
        if code:
            raise RazorError(said or f"the process beside this one ended with {code} (a negative code: by that signal)")
    return wait
