"""kmpc: learning-enhanced nonlinear MPC with KNODE ensembles (Chee, Hsieh, Matni, L4DC 2023), a course and a
reproduction. Importing it holds the numeric libraries to the study's instruction set (:mod:`kmpc.cpu`)."""
from .cpu import pin_numeric_paths

pin_numeric_paths()  # before torch or numpy's BLAS start: every process that computes a stage imports kmpc first
