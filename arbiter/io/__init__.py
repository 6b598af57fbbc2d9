"""The I/O layer: MAVLink (frame codec and constants, signing, the arbiter's link), Zenoh (sessions,
the arbiter's link), tlog files, recordings, and what every command line shares (argparse types,
signals). Imports :mod:`arbiter.core` for the events and actions it carries; never the service,
the tools or the simulators, which all use it."""
