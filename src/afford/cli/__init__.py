"""The ``afford`` command line (typer).

Each group of commands lives in its own private module with a ``register(app)``
function; this module only assembles them and turns input errors into one line
on stderr with exit code 2, and Ctrl-C into one line with exit code 1. Bugs
keep their traceback.
"""

from __future__ import annotations

import errno
import sys

import typer

from afford._errors import AffordError

app = typer.Typer(
    name="afford",
    help="Teach a car to read the road from one camera image: collect, auto-label, train, evaluate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)



def _version(value: bool) -> None:
    if value:
        from afford import __version__

        print(f"afford {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Teach a car to read the road from one camera image: collect, auto-label, train, evaluate."""


from afford.cli import (  # noqa: E402  (the app must exist before commands register on it)
    _dataset,
    _demo,
    _evaluate,
    _imagery,
    _kitti,
    _label,
    _osm,
    _synth,
    _train,
)

for _module in (_osm, _label, _imagery, _dataset, _train, _evaluate, _kitti, _synth, _demo):
    _module.register(app)


INTERRUPTED = "afford: interrupted (rerun the same command to resume)"


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit code (0 ok, 1 interrupted, 2 bad input or usage)."""
    try:
        app(args=argv, prog_name="afford")
    except SystemExit as exc:  # typer/click exit normally through SystemExit
        if _caused_by_interrupt(exc):  # typer turns Ctrl-C into exit 130 without a word
            print(INTERRUPTED, file=sys.stderr)
            return 1
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        return 1
    except AffordError as exc:
        print(f"afford: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # the system refused a file (no permission, a read-only or full disk): the user's to fix, so one
        # line naming it, as for bad input; an OSError without a file name stays a bug with a traceback
        if exc.filename is None or (not isinstance(exc, _USER_OS_ERRORS) and exc.errno not in _USER_ERRNOS):
            raise
        print(f"afford: error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


_USER_OS_ERRORS = (PermissionError, FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError)
_USER_ERRNOS = frozenset({errno.EROFS, errno.ENOSPC, errno.EDQUOT})


def _caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among the causes of ``exc`` (typer raises ``Exit(130) from`` it)."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


def run() -> None:  # pragma: no cover - console entry point
    sys.exit(main())
