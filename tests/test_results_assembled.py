"""experiments/RESULTS.md is assembled from experiments/results/*.md: an edit made to RESULTS.md alone
would be lost at the next ``python experiments/assemble_results.py``, so the two must agree."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "assemble_results.py"


def test_results_md_is_the_assembly_of_its_parts():
    spec = importlib.util.spec_from_file_location("assemble_results", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert (SCRIPT.parent / "RESULTS.md").read_text() == mod.assemble(), (
        "experiments/RESULTS.md differs from its parts: edit experiments/results/*.md, then run "
        "python experiments/assemble_results.py")
