"""The `mddpg` subcommands, one module each (Typer functions that parse, call and print)."""
