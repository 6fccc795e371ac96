"""System identification of a shear frame from measured accelerations (``quakeloop identify``).

``modal`` finds the modes in the data, ``frame_model`` predicts the frame's response to the measured
inputs, ``analysis.design.sysid_problem`` is the thesis's GA over it, ``polish`` the least-squares
finish, ``run`` the whole chain and ``system_toml`` the system config it writes.
"""
