"""The statements notebook 08 makes about the sensitivity study, checked against the committed study
(``figures/sensitivity.json`` and the report's seeds): when a re-made study moves a number the text relies on, a
test here names the statement. The notebook prints the verdicts; this is where they are held to the numbers."""
import json

import numpy as np
import pytest

from kmpc.study.claims import CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS
from kmpc.study.report import figures_dir, load_results, pooled
from kmpc.study.sensitivity.report import current_study
from kmpc.study.sensitivity.variants import VARIANTS, closed_loop_table, effects, perturbed_pairs, table

PAPER = {label: q.paper for label, q in (PREDICTION_COLUMNS | CLOSED_LOOP_COLUMNS).items() if q.paper is not None}
F1E, F1D = "F1 Equal below singles, one-step [%]", "F1 Different below singles, one-step [%]"
F2S, F2G = "F2 Different beats Equal, one-step [% of runs]", "F2 Different below singles, one-step [%]"
F1S, F2A = "F1 Different beats Equal, one-step [% of runs]", "F2 Different beats the average model [% of runs]"
NONE = "no effect found"


@pytest.fixture(scope="module")
def nb():
    """The notebook's view of the study: the rows per variant, their effects, the closed-loop entries."""
    claims, _ = pooled(load_results(figures_dir()))
    study, _ = current_study(json.loads((figures_dir() / "sensitivity.json").read_text()), claims)
    choices = lambda part: [n for n in VARIANTS if n in part and VARIANTS[n].group == "choice" and n != "headline"]
    rows, cl_rows = table(study), closed_loop_table(study)
    pairs = perturbed_pairs(study)

    class S:
        pass
    ns = S()
    ns.F, ns.EF, ns.study, ns.shown, ns.cl_shown, ns.pairs = rows, effects(study), study, choices(rows), \
        choices(cl_rows), pairs
    ns.verdict = lambda v, c: ns.EF[v][c]["verdict"]
    ns.pen = lambda v: study["closed_loop"][v]["pendulum"]
    ns.change = lambda n, c: pairs[n][c]["perturbed"][0] - pairs[n][c]["plain"][0]
    return ns



def test_terminal_set(nb):
    """The terminal set: the same F3 numbers without it and with ten times the paper's gamma, seed by seed."""
    for v in ("no-terminal-set", "terminal-set-x10"):
        assert v in nb.cl_shown and sorted(nb.pen(v)) == ["0", "1", "2"]
        for s, e in nb.pen(v).items():
            h = nb.pen("headline")[s]
            assert all(abs(e[k] - h[k]) < 0.01 for k in ("equal_ss_reduction_pct", "different_ss_reduction_pct")), (v, s)
            assert e["ensembles_lower_both"] == h["ensembles_lower_both"] and e["fallbacks"] == 0


def test_last_epoch(nb):
    """The epoch: Different's F1 gain falls below every headline seed; in closed loop the single models gain."""
    assert "best-epoch" in nb.shown and "best-epoch" in nb.cl_shown and len(nb.F["best-epoch"][F1D]) == 5
    assert nb.verdict("best-epoch", F1D) == "away from the paper" and max(nb.F["best-epoch"][F1D]) < min(nb.F["headline"][F1D])
    assert np.median(nb.F["best-epoch"][F1D]) < 20 and nb.EF["best-epoch"][F1E]["shift"] < -10
    assert nb.verdict("best-epoch", F1E) == NONE and nb.verdict("best-epoch", F2S) == NONE
    assert sum(g > 7 for g in nb.F["best-epoch"][F2G]) == 3 and max(nb.F["headline"][F2G]) < 6
    be, hd = nb.pen("best-epoch"), nb.pen("headline")
    assert [be[s]["ss_room_pct"] < hd[s]["ss_room_pct"] / 2 for s in "012"] == [False, True, True]
    assert abs(be["0"]["ss_room_pct"] - hd["0"]["ss_room_pct"]) < 5
    assert [round(hd[s]["ss_room_pct"]) for s in "12"] == [67, 48] and [round(be[s]["ss_room_pct"]) for s in "12"] == [11, 20]
    assert [be[s]["ensembles_lower_both"] for s in "012"] == [1.0, 0.0, 1.0] and all(hd[s]["ensembles_lower_both"] for s in "012")
    assert min(be[s]["different_ss_reduction_pct"] for s in "012") < -40 and max(be[s]["equal_ss_reduction_pct"] for s in "012") > 75


def test_full_batch(nb):
    """One Adam step per epoch on all samples: F1 away from the paper, the quadrotor's models differ far more; not chaotic."""
    FB = nb.F["full-batch"]
    assert "full-batch" in nb.shown and len(FB[F1D]) == 5
    assert nb.verdict("full-batch", F1D) == "away from the paper" and np.median(FB[F1D]) < 25 and nb.verdict("full-batch", F1E) == NONE
    assert sum(a < b for a, b in zip(FB[F1E], nb.F["headline"][F1E])) == 4 and nb.EF["full-batch"][F1E]["shift"] < -20
    assert min(FB[F2G]) > 35 and nb.verdict("full-batch", F2S) == "no gap; the variant moves it" and np.median(FB[F2S]) > PAPER[F2S]
    assert nb.pairs["full-batch"][F1D]["seeds"] == [0] and all(abs(nb.change("full-batch", c)) < 0.01 for c in nb.pairs["full-batch"])
    assert 7.5 < nb.change("headline", F1E) < 8.5 and 9.5 < nb.change("headline", F1D) < 10.5


def test_raw_inputs(nb):
    """Raw inputs: no effect found on any claim; Different's gain and F2's share move away from the paper's."""
    RI = nb.F["raw-inputs"]
    assert "raw-inputs" in nb.shown and len(RI[F1D]) == 5
    assert all(nb.EF["raw-inputs"][c]["verdict"] == NONE for c in nb.EF["raw-inputs"])
    assert nb.EF["raw-inputs"][F1D]["shift"] < -5 and nb.EF["raw-inputs"][F2S]["shift"] < -20
    assert np.median(RI[F1D]) < np.median(nb.F["headline"][F1D]) and np.median(RI[F2S]) < np.median(nb.F["headline"][F2S])
    assert abs(np.median(RI[F1E]) - PAPER[F1E]) < abs(np.median(nb.F["headline"][F1E]) - PAPER[F1E])
    assert nb.EF["raw-inputs"][F1D]["band"][0] < np.median(RI[F1D]) < nb.EF["raw-inputs"][F1D]["band"][0] + 3


def test_bootstrap(nb):
    """Bootstrap resamples: both F1 gains rise, Different's past the paper in every seed."""
    BS = nb.F["bootstrap"]
    assert "bootstrap" in nb.shown and len(BS[F1D]) == 5
    assert nb.verdict("bootstrap", F1D) == "past the paper" and min(BS[F1D]) > max(PAPER[F1D], max(nb.F["headline"][F1D]))
    assert nb.verdict("bootstrap", F1E) == "no gap; the variant moves it" and nb.EF["bootstrap"][F1E]["shift"] > 15
    assert sum(a > b for a, b in zip(BS[F1E], nb.F["headline"][F1E])) == 4 and nb.verdict("bootstrap", F2S) == NONE


def test_noisy_states(nb):
    """Noisy states: F1 away from the paper; on the quadrotor Different's weights fit noise."""
    NS = nb.F["noisy-states"]
    assert "noisy-states" in nb.shown and len(NS[F1D]) == 5
    assert nb.verdict("noisy-states", F1D) == "away from the paper" and nb.EF["noisy-states"][F1E]["shift"] < -15
    assert nb.verdict("noisy-states", F1E) == NONE and max(NS[F2S]) <= 6.7
    assert np.median(NS["F2 Different beats the average model [% of runs]"]) < 50


def test_noisy_states_chaos(nb):
    """With noisy data the pendulum's training is not chaotic, the quadrotor's is: its gain moves as the headline's does."""
    assert nb.pairs["noisy-states"][F1D]["seeds"] == [0] and all(abs(nb.change("noisy-states", c)) < 0.01 for c in (F1E, F1D, F1S))
    assert -1.3 < nb.change("noisy-states", F2G) < -1.1 and -1.2 < nb.change("headline", F2G) < -1.0
    assert round(nb.change("noisy-states", F2A), 1) == -3.3 and [round(nb.pairs[n][F2G]["plain"][0], 1) for n in ("noisy-states", "headline")] == [3.0, 1.7]


def test_four_circles(nb):
    """Four circles: F2's share past the paper, above the headline's interval; the ensembles gain more in every seed."""
    FC = nb.F["four-circles"]
    assert "four-circles" in nb.shown and len(FC[F2S]) == 5
    assert nb.verdict("four-circles", F2S) == "no gap; the variant moves it" and np.median(FC[F2S]) > PAPER[F2S]
    assert nb.EF["four-circles"][F2S]["band"][1] < np.median(FC[F2S]) and sum(v >= 90 for v in FC[F2S]) == 3
    assert [round(v) for v in FC[F2S][:3]] == [50, 57, 100]
    assert min(nb.F["headline"][F2S]) < np.median(FC[F2S][:3]) < max(nb.F["headline"][F2S]) < np.median(FC[F2S])
    assert all(a > b for a, b in zip(FC[F2G], nb.F["headline"][F2G])) and min(FC[F2G]) > max(nb.F["headline"][F2G])
