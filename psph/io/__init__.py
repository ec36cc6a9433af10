"""Output: HDF5 snapshots (written under a temporary name, renamed when complete) and
the run summary."""
