"""The layering (DEVELOPERS.md "Layers"): the import-linter contracts in pyproject.toml hold (apps ->
services -> interfaces -> runtime, no service importing another), and no module takes part in an import
cycle."""
from __future__ import annotations

import os
import subprocess
import sys

import grimp

from tests.conftest import ROOT


def test_the_import_linter_contracts_hold():
    lint = os.path.join(os.path.dirname(sys.executable), "lint-imports")  # the venv's, beside its python
    run = subprocess.run([lint], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "0 broken" in run.stdout


def test_no_import_cycles():
    graph = grimp.build_graph("sculptbot", "services")
    cycles = set()
    for module in sorted(graph.modules):
        for imported in graph.find_modules_directly_imported_by(module):
            if graph.chain_exists(imported=module, importer=imported):
                cycles.add(tuple(sorted((module, imported))))
    assert not cycles, f"import cycles through: {sorted(cycles)}"
