"""A case study's description (:class:`Case`): what builds it, sizes its runs and judges them. Each case folder
(``kmpc/cases/<name>/``) makes one; :mod:`kmpc.cases` registers them."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..params import CaseStudy
from ..profiles import Profile, get_profile


@dataclass(frozen=True)
class Case:
    """One case study: what is needed to build it, size its runs and judge them.

    ``system``: the :class:`kmpc.systems.System` subclass, called with a :class:`kmpc.params.CaseStudy`;
    ``config``: its parameters; ``paper``: a case of the paper's study (its claims are checked by the report);
    ``sizes``: the :class:`kmpc.profiles.Profile` its runs use whatever ``KMPC_PROFILE`` says (``None``: the active
    profile); ``metrics``: ``{label: f(system, run) -> float}`` of a closed-loop run; ``claims`` and ``variants``:
    the names of the paper's claims and of the sensitivity variants that concern it; ``bench_calls(system, rng,
    n)``: ``n`` plant calls ``(x, u)`` to time, ``plant_samples`` samples each; ``notebooks``: those that teach it.
    A field left empty on a paper case is still kept by the study's modules (see the module's docstring).
    """
    name: str
    system: type
    config: CaseStudy
    paper: bool = False
    sizes: Profile | None = None
    metrics: dict = field(default_factory=dict)
    claims: tuple = ()
    variants: tuple = ()
    bench_calls: object = None
    plant_samples: int | None = None
    notebooks: tuple = ()

    def make(self, config: CaseStudy | None = None):
        """The :class:`kmpc.systems.System` of this case, with its parameters or ``config`` (a variant)."""
        return self.system(self.config if config is None else config)

    def profile(self, seed: int | None = None) -> Profile:
        """The sizes its runs use: its own ``sizes`` (with ``seed`` if given), else the active profile."""
        if self.sizes is None:
            return get_profile(seed=seed)
        return self.sizes if seed is None else _with_seed(self.sizes, seed)


def _with_seed(profile, seed):
    from dataclasses import replace
    if int(seed) != seed or seed < 0:
        raise ValueError(f"a seed must be a non-negative integer, got {seed!r}")
    return replace(profile, seed=int(seed))
