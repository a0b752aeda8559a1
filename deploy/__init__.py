"""Launching: the command line, plots, and (later) router, launcher and scenarios."""
