"""The `harvest` command line: a thin shell over the public functions of each layer."""
