"""The ``vla-shield`` command line: thin wrappers over library functions."""
