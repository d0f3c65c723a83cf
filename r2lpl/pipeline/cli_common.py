"""What every `r2lpl` command shares: the root Typer app, the consoles, the one-line error, and
commands whose options are a stage config type's fields (`config_options`, `run_config_command`)."""

from __future__ import annotations

import functools
import inspect
import typing
from typing import Annotated, Any, Callable, Optional

import typer
from rich.console import Console

from r2lpl import configs

app = typer.Typer(help="R²LPL: rollout-retrieval lifelong policy learning for driving planners.",
                  no_args_is_help=True, pretty_exceptions_enable=False)
console = Console(stderr=True)
out_console = Console()


def fail(message: str) -> None:
    """Print ``error: message`` on one line (however narrow the terminal) and exit with status 2."""
    from rich.markup import escape

    console.print(f"[red]error:[/red] {escape(message)}", soft_wrap=True)
    raise typer.Exit(2)


SET_HELP = "Any field: field=value, the value as YAML (repeatable), e.g. train.max_steps=2."


def config_options(cls: type, skip: tuple[str, ...] = ()) -> Callable[[Callable], Callable]:
    """Decorator: one ``--field-name VALUE`` option per field of the config class ``cls`` (less
    ``skip``), its help the field's description, type, bounds and default (`configs.describe`),
    and a repeatable ``--set field=value`` for the rest. The command receives them all as
    ``overrides: list[str]`` of ``field=value`` (the options first, then ``--set``), to be read
    as `pipeline.config` reads ``--set`` (`config.section_from`): values are YAML, the class checks them."""
    from rich.markup import escape

    rows = [row for row in configs.describe(cls) if row[0] not in skip]

    def decorate(fn: Callable) -> Callable:
        sig = inspect.signature(fn)
        hints = typing.get_type_hints(fn, include_extras=True)
        own = [p.replace(annotation=hints.get(p.name, p.annotation))
               for p in sig.parameters.values() if p.name != "overrides"]
        added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[
            Optional[str], typer.Option(f"--{name.replace('_', '-')}", metavar="VALUE", show_default=False,
                                        help=escape(f"{text[:1].upper()}{text[1:]} [{type_}; default {default!r}]"))])
                 for name, type_, default, text in rows]
        added.append(inspect.Parameter("set_", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[
            Optional[list[str]], typer.Option("--set", metavar="FIELD=VALUE", help=SET_HELP)]))

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            values = {name: kwargs.pop(name) for name, *_ in rows}
            given = [f"{name}={value}" for name, value in values.items() if value is not None]
            given += list(kwargs.pop("set_") or ())
            return fn(**kwargs, overrides=given)

        params = own + added
        command.__signature__ = sig.replace(parameters=params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        return command

    return decorate


def run_config_command(ctx: typer.Context, fn: Callable, config_type: Callable[[], type],
                       skip: tuple[str, ...] = ()) -> None:
    """Run ``fn`` on the words after the command's name, as a command whose options are built
    now (`config_options`) from the config class ``config_type()`` returns. So a command that is
    not run never imports its config type, nor what that imports (the pretrain section brings
    the simulator and numba: ~2 s of CPU for every `r2lpl` start). Exits as the command does."""
    command = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    command.command(help=fn.__doc__)(config_options(config_type(), skip)(fn))
    command(args=list(ctx.args), prog_name=ctx.command_path)
