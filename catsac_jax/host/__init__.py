"""The host side of a run: the command line, building and compiling the programs, metrics and
their files, how a run stops, memory, and runs over several processes."""
