"""The package's shape: layers that point one way, and a new baseline that is one file plus one
registration (the example of ``dogm_jax/ARCHITECTURE.md``, executed)."""

import ast
import importlib.util
import pathlib
import re
import sys

import jax
import pytest
from conftest import TINY

import dogm_jax
from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval.evaluate import run_evaluation
from dogm_jax.models import family_of, register
from dogm_jax.models.family import _FAMILIES
from dogm_jax.train.loop import restore_trained, train
from dogm_jax.train.predict import trained_predictor

PACKAGE = pathlib.Path(dogm_jax.__file__).parent

# Layer of each top-level part of dogm_jax (see ARCHITECTURE.md): a part may import parts of
# its own layer or below.
LAYERS = {"errors": 0, "checks": 1, "grid": 2, "geometry": 3, "scene": 3, "filter": 4, "sim": 5, "data": 6,
          "eval": 7, "viz": 7, "models": 8, "config": 9, "train": 10}


def part_of(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def imports_of(path: pathlib.Path) -> set[str]:
    """Every module a file imports (module level and inside functions)."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def package_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(("dogm_jax", *path.relative_to(PACKAGE).with_suffix("").parts))
        source = part_of(module)
        for name in imports_of(path):
            if name.split(".")[0] == "experiments":
                graph.setdefault(source, set()).add("experiments")
            elif name.startswith("dogm_jax.") and name.count(".") >= 1:
                target = name.split(".")[1]
                if target in LAYERS and target != source:
                    graph.setdefault(source, set()).add(target)
    return graph


def test_no_package_imports_one_above_it():
    graph = package_graph()
    assert set(LAYERS) >= set(graph) - {"__init__"}, f"parts without a layer: {set(graph) - set(LAYERS)}"
    print("\nimport graph (part [layer] -> parts it imports):")
    for source in sorted(graph, key=lambda p: (LAYERS.get(p, -1), p)):
        print(f"  {source} [{LAYERS.get(source)}] -> {', '.join(sorted(graph[source], key=LAYERS.get))}")
    upward = [(s, t) for s, targets in graph.items() for t in targets
              if t == "experiments" or LAYERS.get(t, 99) > LAYERS.get(s, -1)]
    assert not upward, f"imports that climb the layers: {upward}"
    # Parts of one layer do not import each other (so no cycle hides inside a layer).
    same = [(s, t) for s, targets in graph.items() for t in targets if LAYERS.get(t) == LAYERS.get(s)]
    assert not same, f"imports between parts of one layer: {same}"


def example_baseline(tmp_path) -> object:
    """The ARCHITECTURE.md example, written to a file of its own and imported."""
    text = (PACKAGE / "ARCHITECTURE.md").read_text()
    code = re.search(r"```python\n(# dogm_jax/models/last_frame_conv.py.*?)```", text, re.S).group(1)
    path = tmp_path / "last_frame_conv.py"
    path.write_text(code)
    spec = importlib.util.spec_from_file_location("last_frame_conv", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["last_frame_conv"] = module
    spec.loader.exec_module(module)
    return module


def test_a_new_baseline_is_one_file_and_one_registration(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    module = example_baseline(tmp_path)
    with pytest.raises(TypeError, match="no model family for a config of type LastFrameConvConfig"):
        family_of(module.LastFrameConvConfig())
    register(module.FAMILY)  # the one registration
    try:
        config = ExperimentConfig(data=TINY, model=module.LastFrameConvConfig(grid_size=32),
                                  train=TrainConfig(batch_size=2, epochs=1, learning_rate=1e-2, target="all", log_every_steps=1),
                                  dataset_dir=str(root))
        result = train(config, tmp_path / "run", log=lambda line: None)
        assert result["step"] >= 1 and result["val"]["val_sequences"] == len(SequenceDataset(root, "val"))
        graphdef, state, record = restore_trained(config, tmp_path / "run")
        val = SequenceDataset(root, "val")
        metrics = run_evaluation(val, trained_predictor(config.model, graphdef, state, val.network_grid), batch_size=2,
                                 target="all")
        assert 0.0 <= metrics["soft_iou_mean"] <= 1.0 and jax.numpy.isfinite(metrics["loss"])
        assert metrics["soft_iou_mean"] == pytest.approx(result["val"]["val_soft_iou_mean"], rel=1e-6)
    finally:
        _FAMILIES.pop(module.LastFrameConvConfig, None)
