"""Design by multi-objective GA: NSGA-II with controlled elitism (Deb and Goel 2001), the population
FIS kernel, the controller-design problem (J1-J4) and the GA system identification (k1..k3, zeta).

Structure follows pymoo's split: ``problem.Problem`` says what is optimized (bounds, batched
``_evaluate``), ``nsga2.NSGA2CE`` says how (ask/tell), and the problems in ``controller_problem`` and
``sysid_problem`` plug the simulations in.
"""
