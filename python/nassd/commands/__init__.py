"""The ``nassd`` command line's fronts, one module per command: each parses its arguments,
calls the library and prints. The commands are assembled in :mod:`nassd.cli`."""
