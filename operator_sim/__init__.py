"""operator_sim: a simulated human operator speaking Eclipse Zenoh.

:mod:`operator_sim.human` is the pure decision model; :mod:`operator_sim.operator` the Zenoh
shell; :mod:`operator_sim.cli` the ``flipteam operator`` command (also ``python -m operator_sim``).
"""
