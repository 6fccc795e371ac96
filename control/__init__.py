"""Semi-active control laws beyond the FIS: an observer every law can use, and the classical baselines.

``observer`` estimates the frame's state from the floor accelerometers and the dampers' load cells;
``clipped_optimal``, ``skyhook`` and ``lyapunov`` turn that estimate into on/off voltages; ``registry``
resolves a controller name or config file into an object behind the ``Controller`` interface.
"""
