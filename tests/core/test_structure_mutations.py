"""tools/mutation_check.py's list still points at real code (issue #26, "What must be shown"): every
mutation's regular expression matches its file exactly once (a renamed, split or edited line makes
this fail, naming the entry to update, instead of the check silently mutating nothing), every new
file it would create does not exist yet, and every test node it names exists. Running the
mutations themselves (minutes, a scratch worktree) is the tool's job, not this test's."""
from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("mutation_check", ROOT / "tools" / "mutation_check.py")
MC = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(MC)


def _test_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}


@pytest.mark.parametrize("m", MC.MUTATIONS, ids=[m["id"] for m in MC.MUTATIONS])
def test_mutation_applies_once_and_names_a_real_test(m):
    path = ROOT / m["file"]
    if m.get("create"):
        assert not path.exists(), f"{m['id']}: {m['file']} exists, the mutation would not be new"
    else:
        assert path.is_file(), f"{m['id']}: {m['file']} not found: update tools/mutation_check.py"
        n = len(re.findall(m["find"], path.read_text(), flags=re.M))
        assert n == 1, f"{m['id']}: pattern matches {n} times in {m['file']}: update tools/mutation_check.py"
    for node in m["tests"]:
        f, _, name = node.partition("::")
        assert (ROOT / f).is_file(), f"{m['id']}: test file {f} not found"
        assert name.split("[")[0] in _test_functions(ROOT / f), f"{m['id']}: no test {name} in {f}"


def test_mutation_ids_are_unique():
    ids = [m["id"] for m in MC.MUTATIONS]
    assert len(ids) == len(set(ids))
