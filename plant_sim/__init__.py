"""plant_sim: the simulated MAVLink 2 vehicle (1-D quadrotor altitude, the paper's eq. (26)).

``plant_sim.dynamics`` is the pure model; ``plant_sim.vehicle`` its MAVLink endpoint;
``plant_sim.cli.main`` the command line (``flipteam plant``, ``python -m plant_sim``).
"""
