"""The reproduction study: cached stages, the paper's claims, the report, the sensitivity study, the
benchmark, and the commands that run them (``python -m kmpc reproduce|report|sensitivity|bench|clean``)."""
