"""drivers: CAN bus, drive protocols and arm drivers."""
