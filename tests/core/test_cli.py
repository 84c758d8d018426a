"""`slotmim_core.cli.App.run`: the shared CLI set-up as a `main(argv) -> int` (slotmim-train's entry point): the
exit status comes back, bad input is one `PROG: error: ...` line and status 2, an interrupt status 130."""

import pytest
import typer

from slotmim_core.cli import App
from slotmim_core.errors import UserError


def _app() -> App:
    app = App(help="a toy command")

    @app.callback(invoke_without_command=True)
    def main(ctx: typer.Context, count: int = typer.Option(1, "--count"), fail: str = typer.Option("", "--fail")):
        if ctx.invoked_subcommand is not None:
            return
        if fail == "user":
            raise UserError("input x is bad;\nfix it")
        if fail == "worker":
            raise UserError("Caught UserError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
                            "last):\n  File \"x.py\", line 1, in f\nslotmim_core.errors.UserError: shard 0.tar: bad")
        if fail == "interrupt":
            raise KeyboardInterrupt
        if fail == "bug":
            raise RuntimeError("a bug keeps its traceback")
        print(f"count {count}")

    @app.command("other")
    def other() -> int:
        return 7

    return app


def test_run_returns_the_exit_status_and_prints_one_line_errors(capsys):
    app = _app()
    assert app.run(["--count", "3"], prog_name="toy") == 0
    assert capsys.readouterr().out == "count 3\n"
    assert app.run(["--fail", "user"], prog_name="toy") == 2
    assert capsys.readouterr().err == "toy: error: input x is bad;\nfix it\n"  # slotmim-train's message, unchanged
    assert app.run(["--fail", "worker"], prog_name="toy") == 2
    assert capsys.readouterr().err == "toy: error: shard 0.tar: bad\n"  # the worker's own message
    assert app.run(["--fail", "interrupt"], prog_name="toy") == 130  # no traceback
    assert "Traceback" not in capsys.readouterr().err
    assert app.run(["other"], prog_name="toy") == 7


def test_run_usage_errors_are_one_line_and_bugs_keep_their_traceback(capsys):
    app = _app()
    assert app.run(["--nosuch"], prog_name="toy") == 2
    err = capsys.readouterr().err
    assert err.startswith("toy: error: No such option: --nosuch") and err.count("\n") == 1
    assert app.run(["--count", "many"], prog_name="toy") == 2
    assert "toy: error:" in capsys.readouterr().err
    assert app.run(["-h"], prog_name="toy") == 0
    assert "a toy command" in capsys.readouterr().out
    with pytest.raises(RuntimeError, match="a bug keeps its traceback"):
        app.run(["--fail", "bug"], prog_name="toy")


def test_an_error_without_a_context_and_an_exit_code_from_the_command(capsys, monkeypatch):
    """A ClickException a command raises itself (no usage context): one line without the help hint. typer.Exit
    from a command: its code. Without rich (typer-slim): the same line, plain."""
    import sys

    from slotmim_core.cli import ClickException, print_error

    app = App(help="a toy command")

    @app.command("boom")
    def boom():
        raise ClickException("plain trouble")

    @app.command("leave")
    def leave():
        raise typer.Exit(code=4)

    with pytest.raises(SystemExit) as info:
        app(["boom"], prog_name="toy")
    assert info.value.code == 1 and capsys.readouterr().err == "error: plain trouble\n"
    assert app.run(["leave"], prog_name="toy") == 4

    @app.command("stop")
    def stop():
        raise typer.Abort()

    assert app.run(["stop"], prog_name="toy") == 130 and capsys.readouterr().err == "toy: interrupted\n"
    monkeypatch.setitem(sys.modules, "rich.console", None)
    print_error("no\nrich here")
    assert capsys.readouterr().err == "error: no rich here\n"
