"""What every `r2lpl` command shares: the root Typer app, the consoles, and the one-line error."""

from __future__ import annotations

import typer
from rich.console import Console

app = typer.Typer(help="R²LPL: rollout-retrieval lifelong policy learning for driving planners.",
                  no_args_is_help=True, pretty_exceptions_enable=False)
console = Console(stderr=True)
out_console = Console()


def fail(message: str) -> None:
    """Print ``error: message`` on one line (however narrow the terminal) and exit with status 2."""
    from rich.markup import escape

    console.print(f"[red]error:[/red] {escape(message)}", soft_wrap=True)
    raise typer.Exit(2)
