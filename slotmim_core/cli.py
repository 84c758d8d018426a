"""What the three CLIs share: a typer app whose user errors are one line and exit 2."""

from __future__ import annotations

import sys
from typing import Any

import typer
from typer.core import TyperGroup

try:  # recent typer carries its own copy of click
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer runs on click itself
    from click.exceptions import ClickException
try:
    from click.exceptions import Abort as ClickAbort
    from click.exceptions import Exit as ClickExit
except ImportError:  # pragma: no cover - a typer without click installed beside it
    ClickAbort = ClickExit = typer.Exit  # type: ignore[assignment,misc]
try:  # click >= 8.2: a group called without arguments raises this to print its help
    from typer._click.exceptions import NoArgsIsHelpError
except ImportError:  # pragma: no cover - older typer (on click itself)
    try:
        from click.exceptions import NoArgsIsHelpError
    except ImportError:  # older click prints the help itself
        NoArgsIsHelpError = ()  # type: ignore[assignment,misc]  # matches no exception

from slotmim_core.errors import UserError
from slotmim_core.log import setup_logging


def one_line(message: str) -> str:
    """A user error's message on one line. An error raised in a DataLoader worker arrives wrapped as
    "Caught X in DataLoader worker process N. Original Traceback ...: X: MESSAGE": keep MESSAGE."""
    text = str(message)
    if "Original Traceback" in text:
        last = [line for line in text.splitlines() if line.strip()][-1]
        text = last.split(": ", 1)[1] if ": " in last else last
    return " ".join(text.split())


def print_error(message: str) -> None:
    """``error: MESSAGE`` on stderr, on one line (newlines in the message are folded)."""
    text = one_line(message)
    try:
        from rich.console import Console
        from rich.markup import escape

        Console(stderr=True, soft_wrap=True, highlight=False).print(f"[bold red]error:[/] {escape(text)}", markup=True)
    except ImportError:
        print(f"error: {text}", file=sys.stderr)


class OneLineUsageError(ClickException):
    """A usage error (unknown option, a value outside its choices or range, a missing argument) as one
    ``error: ...`` line naming the help command, instead of click's usage + hint + error block."""

    def __init__(self, original: ClickException) -> None:
        text = original.format_message().replace("Value error, ", "")
        ctx = getattr(original, "ctx", None)
        if ctx is not None:
            text = f"{text.rstrip('.')} (see `{ctx.command_path} -h`)"
        super().__init__(text)
        self.exit_code = original.exit_code

    def show(self, file: Any = None) -> None:
        print_error(self.format_message())


class OneLineGroup(TyperGroup):
    """Typer's group, with its (and its subcommands') usage errors turned into :class:`OneLineUsageError`."""

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().make_context(*args, **kwargs)
        except (OneLineUsageError, NoArgsIsHelpError):  # the latter prints the help, as it should
            raise
        except ClickException as exc:
            raise OneLineUsageError(exc) from exc

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except (OneLineUsageError, NoArgsIsHelpError):  # the latter prints the help, as it should
            raise
        except ClickException as exc:
            raise OneLineUsageError(exc) from exc


# The conventions of the three commands (builders, slotmim-train, slotmim-eval): -h and --help, typer's shell
# completion (--install-completion), and plain help text: typer's rich mode would read "[dedup]" or
# "[default: 1000]" in a help string as markup and drop it, and would print a <bool> placeholder after flags.
CONVENTIONS: dict[str, Any] = {
    "add_completion": True,
    "pretty_exceptions_enable": False,
    "rich_markup_mode": None,
    "context_settings": {"help_option_names": ["-h", "--help"]},
    "cls": OneLineGroup,
}


class App(typer.Typer):
    """``typer.Typer`` with the shared :data:`CONVENTIONS` (a sub-app passes ``add_completion=False``) that
    sets up logging and turns any :class:`UserError` into one line and exit code 2."""

    def __init__(self, **kwargs: Any) -> None:
        for key, value in CONVENTIONS.items():
            kwargs.setdefault(key, value)
        super().__init__(**kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        setup_logging()
        try:
            return super().__call__(*args, **kwargs)
        except UserError as exc:
            print_error(str(exc))
            sys.exit(2)

    def run(self, argv: list[str] | None = None, prog_name: str | None = None) -> int:
        """Run the command on ``argv`` (default: ``sys.argv[1:]``) and return its exit status instead of leaving
        through ``sys.exit``, for a ``main(argv) -> int`` (slotmim-train's): a :class:`UserError` or a usage error
        is one plain ``PROG: error: MESSAGE`` line on stderr (status 2, a usage error its own), an interrupt
        ``PROG: interrupted`` (status 130)."""
        setup_logging()
        argv = list(sys.argv[1:] if argv is None else argv)
        prog = prog_name or self.info.name or "command"
        command = typer.main.get_command(self)
        try:
            result = command.main(args=argv, prog_name=prog, standalone_mode=False)
            return result if isinstance(result, int) else 0
        except UserError as exc:
            message = str(exc).strip()
            if "Original Traceback" in message:  # raised in a DataLoader worker: keep the original message
                message = one_line(message)
            print(f"{prog}: error: {message}", file=sys.stderr)
            return 2
        except (typer.Exit, ClickExit) as exc:  # pragma: no cover - click's main returns an Exit's code itself
            return exc.exit_code
        except ClickException as exc:  # usage errors: unknown option, missing value, ...
            print(f"{prog}: error: {exc.format_message()}", file=sys.stderr)
            return exc.exit_code
        except (KeyboardInterrupt, typer.Abort, ClickAbort):
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130
