"""Reading and writing Open-H leaves and their videos (pyarrow and PyAV; no torch)."""
