"""Tools around the service: the Zenoh router (``flipteam router``), the health probe
(``python -m arbiter.tools.health``) and the demo that runs plant, arbiter and operator as processes
(``flipteam demo``). The top layer: it may import everything below, the simulators included."""
