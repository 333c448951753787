"""Subcommands of the `pinfactory` command line, one module each."""
