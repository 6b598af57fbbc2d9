"""plant_sim: the simulated MAVLink 2 vehicle (1-D quadrotor altitude, the paper's eq. (26)).

``plant_sim.dynamics`` is the pure model; ``plant_sim.autopilot`` the pure mode/failsafe machine
that flies it; ``plant_sim.config`` the configuration; ``plant_sim.vehicle`` the MAVLink endpoint;
``plant_sim.cli.main`` the command line (``flipteam plant``, ``python -m plant_sim``).
"""
