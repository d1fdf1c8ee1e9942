"""The top layer: the `tdcr` console command (`tdcr_cli.main`) and the end-to-end demo.

Nothing below imports this package; it imports the stages (by name, when a subcommand runs).
"""
