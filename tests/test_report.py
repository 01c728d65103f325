"""The report is generated, never typed; its verdict rules do what the report says; every claim is defined
once; seeds are checked."""
import pytest

from kmpc.profiles import get_profile
from kmpc.study.claims import BASELINES, CLAIMS, CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS, REGISTRY
from kmpc.study.report import README, figures_dir, load_results, readme_with_table, render, verdict


def test_committed_report_is_what_the_report_command_makes():
    text = render(load_results())
    assert (figures_dir() / "REPORT.md").read_text() == text, "figures/REPORT.md is stale: run `python -m kmpc report`"
    readme = README.read_text()
    assert readme_with_table(readme, text) == readme, "README's headline table is stale: run `python -m kmpc report`"


def test_verdict_rules():
    assert verdict("reduction", 18.1, [20.0, 25.0, 16.0]) == "agrees in direction and size"
    assert verdict("reduction", 56.2, [28.0, 30.0]) == "agrees in direction only"
    assert verdict("reduction", 3.8, [-5.0, -2.0, 1.0]) == "disagrees"
    assert verdict("share", 60.0, [100.0]) == "agrees in direction only"
    assert verdict("share", 60.0, [40.0]) == "disagrees"
    assert verdict("yes/no", True, [True, False, True]) == "agrees in 2 of 3 seeds"
    assert verdict("yes/no", True, [True, True]) == "agrees"
    assert verdict("reduction", 3.8, [None]) == "not run"


def test_every_claim_and_baseline_is_defined_once_and_read_from_the_results():
    assert len({q.id for q in REGISTRY}) == len(REGISTRY) == len(CLAIMS) + len(BASELINES)
    assert all(c.kind in ("reduction", "share", "yes/no") and c.paper is not None for c in CLAIMS.values())
    assert all(b.paper is None for b in BASELINES)
    labels = [q.sensitivity.label for q in REGISTRY if q.sensitivity]
    assert len(set(labels)) == len(labels) == len(PREDICTION_COLUMNS) + len(CLOSED_LOOP_COLUMNS)
    text = render(load_results())
    assert all(c.text in text for c in CLAIMS.values()) and all(b.text in text for b in BASELINES if b.report)


def test_seed_switch_moves_cache_and_results_and_rejects_bad_values(monkeypatch):
    p0, p2 = get_profile("paper", 0), get_profile("paper", 2)
    assert p2.seed == 2 and p2.cache_dir != p0.cache_dir and p2.out_dir == figures_dir() / "seeds" / "seed2"
    monkeypatch.setenv("KMPC_SEED", "two")
    with pytest.raises(ValueError, match="KMPC_SEED must be a non-negative integer"):
        get_profile("quick")
    monkeypatch.setenv("KMPC_SEED", "-1")
    with pytest.raises(ValueError, match="non-negative"):
        get_profile("quick")


def test_output_root_moves_figures_and_results_but_not_the_cache(monkeypatch, tmp_path):
    p = get_profile("paper", 1)
    cache = p.cache_dir
    monkeypatch.setenv("KMPC_OUTPUT_ROOT", str(tmp_path))
    assert figures_dir() == tmp_path / "figures" and p.out_dir == tmp_path / "figures" / "seeds" / "seed1"
    assert get_profile("quick").out_dir == tmp_path / "build" / "quick" and p.cache_dir == cache
