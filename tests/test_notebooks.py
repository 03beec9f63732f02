"""The research notebooks run top to bottom at their tiny size, and are committed without outputs."""

import pathlib

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_the_four_notebooks_are_there():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    nbformat = pytest.importorskip("nbformat")
    notebook = nbformat.read(path, as_version=4)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has outputs: clear them"


@pytest.mark.slow
def test_notebooks_execute_at_their_tiny_size(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    # The kernel inherits the environment: the tiny size, outputs under tmp, and a compilation
    # cache of the four kernels' own (03 and 04 compile the same model; the test session's
    # cache is left alone).
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax_cache"))
    monkeypatch.setenv("DOGM_NOTEBOOK_SIZE", "tiny")
    monkeypatch.setenv("DOGM_NOTEBOOK_OUT", str(tmp_path / "notebooks"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    for path in NOTEBOOKS:  # in order: 04 reuses the model 03 trained
        notebook = nbformat.read(path, as_version=4)
        client = nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                                         resources={"metadata": {"path": str(path.parent)}})
        client.execute()
        errors = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
        assert not errors, f"{path.name}: {errors[0]['ename']}: {errors[0]['evalue']}"
    assert (tmp_path / "notebooks" / "tiny" / "forecaster" / "checkpoints").is_dir()
