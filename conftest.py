import os

# The tests and the notebooks nbval runs use the quick profile, a headless backend and no progress bars.
os.environ.setdefault("KMPC_PROFILE", "quick")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("KMPC_PROGRESS", "0")
