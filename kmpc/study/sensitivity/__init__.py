"""The sensitivity study: the paper's claims under named variants of our choices, the training's own chaos, and
the plant-model mismatch swept (``figures/sensitivity.json``).

* :mod:`.variants`: the variants (one switch each, a config passed down to the stages) and what their merged
  results say: the tables, each variant's effect against the headline's interval, the chaos spread;
* :mod:`.run`: ``python -m kmpc sensitivity``, which runs each (variant, system, seed) and merges it in;
* :mod:`.report`: the report's sections on it (``python -m kmpc report``), the mismatch table among them.

Nothing is re-exported: import from the module that holds a name. Reading the results (:mod:`.variants`,
:mod:`.report`) then loads neither torch nor CasADi, which only running the study (:mod:`.run`) needs.
"""
