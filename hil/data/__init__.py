"""The run data: the versioned record row, the run log (live memory map, Parquet) and the
metrics of eq. 43-45. Imports nothing of ours outside this folder but `hil.__version__`.
"""
