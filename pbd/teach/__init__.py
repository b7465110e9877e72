"""Teaching: demonstrations recorded from a motion tracker's export or from the robot itself."""
