"""A case study's description (:class:`Case`): what builds it, sizes its runs and judges them. Each case folder
(``kmpc/cases/<name>/``) makes one; :mod:`kmpc.cases` registers them."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..params import CaseStudy
from ..profiles import Profile, get_profile


@dataclass(frozen=True)
class Case:
    """One case study: what is needed to build it, size its runs and judge them.

    ``system``: the :class:`kmpc.cases.system.System` subclass, called with a :class:`kmpc.params.CaseStudy`;
    ``config``: its parameters; ``paper``: a case of the paper's study (its claims are checked by the report);
    ``sizes``: the :class:`kmpc.profiles.Profile` its runs use whatever ``KMPC_PROFILE`` says (``None``: the active
    profile); ``metrics``: ``{label: f(system, run) -> float}`` of a closed-loop run; ``claims``: the paper's figures
    whose claims concern it (a claim's ``figure``, :mod:`kmpc.study.claims`); ``variants``: the sensitivity variants
    that apply to it alone (:mod:`kmpc.study.sensitivity.variants`; a variant no case names applies to every paper case);
    ``bench_calls(system, rng, n)``: ``n`` plant calls ``(x, u)`` to time, ``plant_samples`` samples each;
    ``near_rest(x)``: random states ``(M, nx)`` about zero moved to about its rest state (``None``: zero is one);
    ``closed_loop_measures(system, runs, singles)``: ``(measured, numbers)`` of the sensitivity study's closed loops,
    each measure's ``{controller: (n_runs,)}`` by the prefix of its room keys and the numbers its claims follow;
    ``mismatch_metrics``: ``(what, room prefix, Equal's key, Different's key)`` of the mismatch sweep;
    ``mismatch_level(plant, headline)``: ``(size, label)`` of a variant's plant-model mismatch; ``notebooks``: those
    that teach it.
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
    near_rest: object = None
    closed_loop_measures: object = None
    mismatch_metrics: tuple = ()
    mismatch_level: object = None
    notebooks: tuple = ()

    def make(self, config: CaseStudy | None = None):
        """The :class:`kmpc.cases.system.System` of this case, with its parameters or ``config`` (a variant)."""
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
