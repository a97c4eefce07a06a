"""The package's layering: nothing outside train/ imports train/ (evaluation, export and the tools
reach a trained policy through acting/restore.py and checkpoint.py); of tools/, only the training
benchmarks do, since they time the training updates themselves."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TRAINING_BENCHMARKS = {"bench_train.py", "bench_parts.py", "bench_pieces.py"}


def imports_train(path: Path) -> list[int]:
    """Line numbers where `path` imports memonav_jax.train or one of its modules."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        if any(n == "memonav_jax.train" or n.startswith("memonav_jax.train.") for n in names):
            lines.append(node.lineno)
    return lines


def test_no_module_outside_train_imports_train():
    package = ROOT / "memonav_jax"
    offenders = {str(p.relative_to(ROOT)): imports_train(p) for p in package.rglob("*.py")
                 if (package / "train") not in p.parents}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_of_the_tools_only_the_training_benchmarks_import_train():
    offenders = {p.name: imports_train(p) for p in (ROOT / "tools").glob("*.py") if p.name not in TRAINING_BENCHMARKS}
    assert {k: v for k, v in offenders.items() if v} == {}
    assert all(imports_train(ROOT / "tools" / name) for name in TRAINING_BENCHMARKS)  # the exception is still needed


def test_the_scan_sees_an_import_of_train(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("import os\nfrom memonav_jax.train import bc\nfrom memonav_jax import train\n")
    assert imports_train(source) == [2, 3]
