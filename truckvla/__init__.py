"""truckvla: the domain library (world, MCAP I/O, action space, expert, steering, metrics, config)."""
