"""The ``lubtwin`` command: one module per subcommand, shared signals and Zenoh options."""
