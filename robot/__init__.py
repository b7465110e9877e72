"""robot: manipulator kinematics, time-parameterisation and preview (see issue 5)."""
