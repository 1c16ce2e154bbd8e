"""Drivers of the core besides the daemon: simulate, traffic days, replay, what-if, recorder."""
