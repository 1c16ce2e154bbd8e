"""The services around the twin: the ``lubtwin`` command line (offline simulator today)."""
