"""Pure cores of robust-ibvs: pose math, robust estimation, the Jacobian model, control,
vision and the simulated cell. Nothing here does I/O or knows about Zenoh or MCAP."""
