"""The suite's order names what exists: a renamed test module or notebook would otherwise drop silently to the end of
the order (or out of the waiting group) and the suite would take longer without failing."""
import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("tests_conftest", ROOT / "tests" / "conftest.py")
_order = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_order)
SLOW_MODULES, WAITING = _order.SLOW_MODULES, _order.WAITING


def test_every_name_in_the_order_is_a_test_module_or_a_notebook():
    names = {p.stem for p in (ROOT / "tests").glob("test_*.py")} | {p.stem for p in (ROOT / "notebooks").glob("*.ipynb")}
    missing = [n for n in SLOW_MODULES + WAITING if n not in names]
    assert not missing, f"tests/conftest.py names what is not there: {missing}"
    assert len(set(SLOW_MODULES)) == len(SLOW_MODULES), "a name twice in SLOW_MODULES"
    assert set(WAITING) <= set(SLOW_MODULES), "a waiting module is a slow one too: it goes first"
