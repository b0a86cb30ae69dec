"""Control: the arm's kinematics and dynamics (Pinocchio), operational-space (Cartesian
acceleration) control and its compiled kernel, the one safety layer, contact-force estimation,
the real-time loop and the minimum-jerk trajectory. Imports only the foundation modules and
:mod:`pbhw.interfaces`."""
