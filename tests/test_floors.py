"""The packages' floors: imports flow one way (docs/design.md).

``skywire`` at the bottom; ``simbridge`` (the world) and ``companion`` (onboard) are siblings that
share only ``skywire``; ``policies`` above both; ``tools`` on top. Checked on the source (every
import statement, also those inside functions), so a lazy import cannot hide a wrong floor.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = {"skywire", "simbridge", "companion", "policies", "tools"}
# package -> what it may import of ours, and third-party roots it must never import
ALLOWED = {
    "skywire": ({"skywire"}, {"torch", "pybullet", "stable_baselines3", "gymnasium", "onnx"}),
    "simbridge": ({"skywire", "simbridge"}, {"torch", "stable_baselines3", "onnx", "onnxruntime"}),
    "companion": ({"skywire", "companion"}, {"torch", "pybullet", "stable_baselines3", "gymnasium", "onnx"}),
    "policies": ({"skywire", "simbridge", "companion", "policies"}, set()),
}


def _root(module: str) -> str:
    """The package a module belongs to: ours by its name under ``skydodge.``, others by their first name."""
    parts = module.split(".")
    return parts[1] if parts[0] == "skydodge" and len(parts) > 1 else parts[0]


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            roots |= {_root(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(_root(node.module))
    return roots


def test_our_code_imports_our_packages_only_under_skydodge():
    """``pip install .`` installs one import name, skydodge: a bare ``import policies`` would not resolve."""
    bare = {}
    for package in sorted(OURS):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
                if any(n.split(".")[0] in OURS for n in names):
                    bare.setdefault(str(path.relative_to(ROOT)), []).extend(names)
    assert not bare, bare


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_its_floor(package):
    ours_ok, banned = ALLOWED[package]
    wrong = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        roots = imported_roots(path)
        bad = (roots & OURS - ours_ok) | (roots & banned)
        if bad:
            wrong[str(path.relative_to(ROOT))] = sorted(bad)
    assert not wrong, f"imports across the floors: {wrong}"


def test_floor_check_sees_a_lazy_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from skydodge.policies.networks import X\n    import torch.nn\n")
    assert imported_roots(f) == {"policies", "torch"}
