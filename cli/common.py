"""Shared pieces of the commands: recording options, summaries, the error wrapper.

Only click is imported here: ``piezo-ident --help`` must stay instant.
"""

from __future__ import annotations

import json
import sys
import warnings

import click

from piezo_ident.errors import PiezoIdentError, PiezoIdentWarning

class AxisName(click.ParamType):
    """An axis name: a letter followed by letters, digits or ``_`` (``x``, ``y``, ``a1``)."""

    name = "NAME"

    def convert(self, value, param, ctx):
        from piezo_ident.io.axes import AXIS_NAME

        text = str(value).strip()
        if not AXIS_NAME.fullmatch(text):
            self.fail(f"{value!r} is not an axis name (a letter followed by letters, digits or '_': x, y, a1)",
                      param, ctx)
        return text


AXIS = AxisName()
UNITS = click.Choice(["m", "mm", "um", "nm"])


def recording_options(fn):
    """``--time-col``, ``--input-col``, ``--output-col``, ``--output-unit``, ``--sensor-gain``, ``--sample-time``,
    ``--trust-units``.

    The recording options of docs/file-formats.md, recordings (:func:`piezo_ident.io.recording.load_axis_data`).
    """
    opts = [
        click.option("--time-col", default=None, metavar="NAME",
                     help="Time column in s (default 't'; 'none' when the file has no time column)."),
        click.option("--input-col", default=None, metavar="NAME",
                     help="Input-voltage column in V, or in the voltage unit of its header, e.g. 'u_y [mV]' "
                          "(default u_<axis>; a 1-based number for text files without a header)."),
        click.option("--output-col", default=None, metavar="NAME",
                     help="Measured-deflection column (default <axis>)."),
        click.option("--output-unit", type=UNITS, default=None,
                     help="Unit of the output column, converted to µm (default: the unit in its header, "
                          "e.g. 'y [nm]', else µm)."),
        click.option("--sensor-gain", "sensor_gain_um_per_v", type=float, default=None, metavar="UM_PER_V",
                     help="Gain of the sensor in µm/V, for an output column holding the sensor's voltage "
                          "('y [V]', 'y [mV]', or a column without a unit)."),
        click.option("--sample-time", "sample_time_s", type=float, default=None, metavar="S",
                     help="Sample time in s, for files without a time column."),
        click.option("--trust-units", is_flag=True,
                     help="Accept a scale no piezo actuator has (a gain over 1 mm/V or under 10 nm/V, a range "
                          "over 10 mm, over 2 kV beyond the stated voltage limits, a sample time outside "
                          "1 us..1 s or far from the model's): refused otherwise as a likely unit mistake."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


#: where ``--json`` is noted for the error wrapper (``ctx.meta`` is shared by a command's context and its group's)
_JSON_KEY = "piezo_ident.as_json"


def _note_json(ctx: click.Context, param: click.Parameter, value: bool) -> bool:
    if value:
        ctx.meta[_JSON_KEY] = True
    return value


def json_option(fn):
    """``--json``: print the result summary (or, on an error, ``{"error": "..."}``) as one JSON object on stdout.

    Eager: noted before the other options are checked, so that their errors are in JSON too.
    """
    return click.option("--json", "as_json", is_flag=True, is_eager=True, callback=_note_json,
                        help="Print the result summary as one JSON object on stdout (on an error: "
                             "{\"error\": \"<the sentence>\"}, the sentence also on stderr).")(fn)


def writable_file(ctx: click.Context, param: click.Parameter, value):
    """Option callback: the file an option names can be written (checked before the command's work)."""
    if value is not None:
        from piezo_ident.io.files import check_output_file

        check_output_file(value, _named(param))
    return value


def writable_folder(ctx: click.Context, param: click.Parameter, value):
    """Option callback: the folder an option names can be written into or created (before the command's work)."""
    if value is not None:
        from piezo_ident.io.files import check_output_folder

        check_output_folder(value, f"into {_named(param)}")
    return value


def _named(param: click.Parameter) -> str:
    """How a message names the option or argument: ``--output``, ``PLAN_DIR``."""
    if isinstance(param, click.Option):
        return max(param.opts, key=len)
    return param.human_readable_name


def _error_out(message: str, as_json: bool) -> None:
    """The one way an error is said: ``Error: <message>`` on stderr, and with --json ``{"error": ...}`` on stdout."""
    click.echo(f"Error: {message}", err=True)
    if as_json:
        try:
            click.echo(json.dumps({"error": message}))
        except OSError:                           # the standard output itself failing: stderr has said it
            pass


def emit(summary: dict, as_json: bool, text: str | None = None) -> None:
    """Print a summary: human text, or one JSON object when ``--json`` was given."""
    if as_json:
        from piezo_ident.io.files import to_json_types

        say(json.dumps(to_json_types(summary), allow_nan=False))
    elif text:
        say(text)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    text = str(message)
    click.echo(f"warning: {text}", err=True)


class PiezoGroup(click.Group):
    """A group that turns library errors and usage errors into one sentence and exit code 2."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        # a usage error may come before --json is parsed: then the command line says whether it was given
        words = list(sys.argv[1:] if args is None else args)
        as_json = "--json" in words[: words.index("--")] if "--" in words else "--json" in words
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except OSError as exc:      # invoke handles the commands' own: this is click printing --help or --version
            failed = _stdout_failure(exc, outside_command=True)
            if failed is None:
                raise
            sys.exit(failed)
        except click.exceptions.NoArgsIsHelpError as exc:
            click.echo(exc.ctx.get_help(), err=True)
            sys.exit(2)
        except click.UsageError as exc:
            # click would print the usage block and a hint first: the house rule is one sentence
            where = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
            message = " ".join(exc.format_message().split()).rstrip(".")
            _error_out(f"{message}{where}.", as_json)
            sys.exit(2)
        except click.ClickException as exc:
            _error_out(_sentence(exc.format_message()), as_json)
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("Aborted.", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)

    def invoke(self, ctx: click.Context):
        old = warnings.showwarning
        warnings.showwarning = _show_warning
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("always", PiezoIdentWarning)
                warnings.showwarning = _show_warning
                return super().invoke(ctx)
        except PiezoIdentError as exc:
            _fail(ctx, str(exc))
        except OSError as exc:
            code = stdout_failure(exc)
            if code is not None:                  # the output's reader left, or its disk is full: not bad input
                ctx.exit(code)
            # any file-system failure the library did not already word (full disk, read-only, ...)
            where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
            _fail(ctx, f"cannot use{where}: {exc.strerror or exc}")
        finally:
            warnings.showwarning = old


#: the exit code of a command whose output's reader went away: click's own for the same case (--help | true)
BROKEN_PIPE_EXIT = 1


class StandardOutputError(OSError):
    """Writing what a command says (:func:`say`, its ``--help``) failed: the standard output, not a file."""


class PiezoCommand(click.Command):
    """A command whose ``--help``, printed while its arguments are parsed, fails as :class:`StandardOutputError`
    when the standard output does (parsing itself opens no file: click words its own file errors)."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise StandardOutputError(exc.errno, exc.strerror) from exc


def say(text: str) -> None:
    """``click.echo(text)`` on the standard output; its failure raised as :class:`StandardOutputError`."""
    try:
        click.echo(text)
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise StandardOutputError(exc.errno, exc.strerror) from exc


def stdout_failure(exc: OSError) -> int | None:
    """The exit code when ``exc`` is the standard output failing (else None), after saying so.

    A closed pipe (``piezo-ident demo | head -1``) ends quietly with :data:`BROKEN_PIPE_EXIT`; any other
    failure of the standard output (a full disk behind ``> file``: :class:`StandardOutputError`, or an
    ``OSError`` while click printed ``--help``/``--version``, ``outside_command``) gets one sentence on the
    standard error and exit 1: the files the command wrote are whole, what it printed is not.  Either way the
    standard output is pointed at the null device, so that nothing tries to write the rest of it again on the
    way out.
    """
    return _stdout_failure(exc, outside_command=False)


def _stdout_failure(exc: OSError, outside_command: bool) -> int | None:
    if isinstance(exc, BrokenPipeError):
        code = BROKEN_PIPE_EXIT
    elif isinstance(exc, StandardOutputError) or outside_command and getattr(exc, "filename", None) is None:
        try:
            click.echo(f"Error: cannot write to the standard output: {exc.strerror or exc}.", err=True)
        except OSError:
            pass
        code = 1
    else:
        return None
    silence_stdout()
    return code


def silence_stdout() -> None:
    """Point the standard output at the null device (after it failed: nothing is written to it again)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _sentence(message: str) -> str:
    message = " ".join(message.split())
    if not message.endswith((".", "?", "!")):
        message += "."
    return message


def _fail(ctx: click.Context, message: str) -> None:
    _error_out(_sentence(message), bool(ctx.meta.get(_JSON_KEY)))
    ctx.exit(2)

