"""The one profile switch: how heavy a run is.

The profile is read from the environment variable ``KMPC_PROFILE`` (and its seed from
``KMPC_SEED``, the output root from ``KMPC_OUTPUT_ROOT``, the study from ``KMPC_STUDY``) here and nowhere else.
``quick`` exercises every code path in minutes (CI); ``paper`` uses the paper's settings.
"""
from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass, field, replace

ROOT = pathlib.Path(__file__).resolve().parent.parent
ENV_VAR = "KMPC_PROFILE"
SEED_VAR = "KMPC_SEED"
OUTPUT_ROOT_VAR = "KMPC_OUTPUT_ROOT"
STUDY_VAR = "KMPC_STUDY"
DEFAULT = "quick"  # a notebook or a test without a switch: minutes (the stored outputs are the paper's)
STUDY_DEFAULT = "paper"  # the study's commands (reproduce, verify, clean) without a switch: the paper's settings
# the study a run writes to: the published one (figures/, the stored notebooks), or the one being made on new code
# (figures/next/, same layout, until ``reproduce --promote`` makes it the published one)
STUDIES = ("published", "next")
NEXT = pathlib.Path("figures") / "next"  # the next study's folder, relative to the output root


def output_root() -> pathlib.Path:
    """Where outputs go: ``$KMPC_OUTPUT_ROOT`` if set (``reproduce`` points its kernels at a staging folder), else
    the repository; read at call time, so that a kernel started with the variable writes nowhere else."""
    return pathlib.Path(os.environ.get(OUTPUT_ROOT_VAR) or ROOT)


@dataclass(frozen=True)
class Profile:
    """Sizes of every experiment; the paper's settings are in ``PROFILES['paper']``."""

    name: str
    epoch_scale: float          # fraction of the paper's training epochs
    n_test: int                 # test trajectories for F1/F2
    test_duration: float        # seconds per test trajectory
    n_closed_loop: int          # closed-loop runs for F3/F4
    closed_loop_duration: float | dict = field(default_factory=dict)  # seconds of each closed-loop run: one value
                                                 # for every case, or {case name: seconds} (closed_loop_seconds)
    data_duration_scale: float = 1.0  # fraction of the paper's 20 s of training data
    sample_scale: float = 1.0   # fraction of the samples of X_f on which Theorem 1's conditions are checked
    seed: int = 0
    study: str = "published"    # one of STUDIES: where its outputs go (not what they are: no stage key reads it)

    def size(self, field_name: str, name: str):
        """The profile's ``field_name`` for the case study ``name``: a dict's entry for it (``None`` if it has
        none), else the value, which holds for every case (what the runs use and what a stage key reads)."""
        v = getattr(self, field_name)
        return v.get(name) if isinstance(v, dict) else v

    def closed_loop_seconds(self, name: str) -> float:
        """The seconds of each closed-loop run of the case study ``name``."""
        seconds = self.size("closed_loop_duration", name)
        if seconds is None:
            raise ValueError(f"profile {self.name!r} gives no closed-loop seconds for {name!r}: add it to its "
                             f"closed_loop_duration")
        return seconds

    def samples(self, n: int) -> int:
        """``n`` samples of the paper profile scaled to this profile (at least 100)."""
        return max(100, int(round(n * self.sample_scale)))

    @property
    def out_dir(self) -> pathlib.Path:
        """Where figures and results go, under :func:`output_root`."""
        return self.output_dir(output_root())

    def output_dir(self, root: pathlib.Path) -> pathlib.Path:
        """Where figures and results go under ``root``: ``figures/`` only for ``paper`` (further seeds in
        ``figures/seeds/seed<k>/``, so that the report can be rebuilt from committed files), else ``build/<name>/``;
        the next study's in ``figures/next/`` (``paper``) and ``build/next/<name>/``, in the same layout."""
        if self.name == "paper":
            base = root / ("figures" if self.study == "published" else NEXT)
            return base if self.seed == 0 else base / "seeds" / f"seed{self.seed}"
        base = root / "build" / self.name if self.study == "published" else root / "build" / "next" / self.name
        return base if self.seed == 0 else base / f"seed{self.seed}"

    def notebooks_dir(self, root: pathlib.Path) -> pathlib.Path:
        """Where ``reproduce`` stores the executed notebooks under ``root``: in place for ``paper`` seed 0 (the next
        study's in ``figures/next/notebooks/``), else ``build/[next/]<name>/seed<k>/notebooks/``."""
        if self.name == "paper" and self.seed == 0:
            return root / "notebooks" if self.study == "published" else root / NEXT / "notebooks"
        base = root / "build" if self.study == "published" else root / "build" / "next"
        return base / self.name / f"seed{self.seed}" / "notebooks"

    @property
    def cache_dir(self) -> pathlib.Path:
        """The stage cache: always in the repository (never staged; its entries are keyed by their inputs)."""
        base = ROOT / "build" / self.name
        return base / "cache" if self.seed == 0 else base / f"seed{self.seed}" / "cache"


PROFILES = {
    "paper": Profile("paper", epoch_scale=1.0, n_test=30, test_duration=10.0, n_closed_loop=30,
                     closed_loop_duration=10.0),
    "quick": Profile("quick", epoch_scale=0.1, n_test=4, test_duration=2.0, n_closed_loop=2,
                     closed_loop_duration=2.0, sample_scale=0.1),
}


def current_study() -> str:
    """The study outputs go to: ``$KMPC_STUDY`` if set, else ``published`` (see :data:`STUDIES`)."""
    study = os.environ.get(STUDY_VAR) or "published"
    if study not in STUDIES:
        raise ValueError(f"unknown study {study!r}: {STUDY_VAR} must be one of {', '.join(STUDIES)} (or unset)")
    return study


def study_profile(name: str | None = None, seed: int | None = None) -> Profile:
    """The profile of a study command: ``name`` (its ``--profile``) if given, else ``$KMPC_PROFILE``, else
    :data:`STUDY_DEFAULT`; the rest as :func:`get_profile`."""
    return get_profile(name or os.environ.get(ENV_VAR) or STUDY_DEFAULT, seed)


def get_profile(name: str | None = None, seed: int | None = None) -> Profile:
    """The active profile: ``name`` if given, else ``$KMPC_PROFILE``, else ``quick``; its seed is
    ``seed`` if given, else ``$KMPC_SEED``, else 0 (data, initialisation and test sets all follow it); its study
    :func:`current_study`."""
    name = name if name is not None else os.environ.get(ENV_VAR, DEFAULT)
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}: {ENV_VAR} must be one of {sorted(PROFILES)}")
    raw = seed if seed is not None else os.environ.get(SEED_VAR, "0")
    try:
        seed = int(raw)
    except ValueError:
        raise ValueError(f"{SEED_VAR} must be a non-negative integer, got {raw!r}") from None
    if seed < 0:
        raise ValueError(f"{SEED_VAR} must be a non-negative integer, got {seed}")
    return replace(PROFILES[name], seed=seed, study=current_study())
