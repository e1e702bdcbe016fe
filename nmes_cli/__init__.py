"""The ``nmes`` command line: one entry point for the science core, the servers and the bridge."""
