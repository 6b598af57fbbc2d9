"""System tests: real processes, UDP sockets and Zenoh sessions on loopback."""
