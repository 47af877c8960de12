"""A SITL-style simulated non-hoverable (fixed-wing) vehicle flying the paper's Eq. 4 kinematics over MAVLink 2."""
