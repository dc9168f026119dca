"""What every command module of the CLI shares (kept free of heavy imports)."""

from __future__ import annotations

import typer


def fail(e: Exception) -> None:
    """Print a PegholeError as one red line on stderr and exit with status 2."""
    from rich.console import Console
    from rich.markup import escape

    # soft_wrap: the terminal wraps, rich does not break a path in two (a copied path must work)
    Console(stderr=True, soft_wrap=True).print(f"[bold red]error:[/] {escape(str(e))}")
    raise typer.Exit(code=2)
