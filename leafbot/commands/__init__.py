"""Tool subcommands of `leafbot`, one module each.

Each module defines `register(subparsers, mcap_subparsers) -> None`, which adds its parser(s) (top-level ones to `subparsers`, `leafbot mcap ...` ones to
`mcap_subparsers`) and sets
`func=<callable(args) -> int>` as the parser default. `leafbot.cli` imports every module
listed in `COMMANDS`; importing a module must be cheap (import heavy libraries inside `func`).
"""

COMMANDS: tuple[str, ...] = ()
