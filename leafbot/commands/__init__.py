"""Tool subcommands of `leafbot`, one module each.

Each module defines `register(subparsers, mcap_subparsers) -> None`: it adds its parsers
(top-level ones to `subparsers`, `leafbot mcap ...` ones to `mcap_subparsers`) and sets
`func=<callable(args) -> int>` as each parser's default. `leafbot.cli` imports every module
listed in `COMMANDS`, so importing one must be cheap: heavy imports go inside `func`.
"""

COMMANDS: tuple[str, ...] = ("recording", "detect", "bench", "trial")
