"""drivers: CAN bus, drive protocols and arm drivers (see issue 6)."""
