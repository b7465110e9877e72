"""robot: manipulator kinematics, time-parameterisation and preview."""
