"""notebooks/: every jupytext percent script runs top to bottom in a Jupyter kernel.

The fast test runs each notebook at a tiny size (``MCALFLOW_NB_N``); the slow test at
its default size, as a reader would. Notebooks are converted with jupytext and executed
with nbclient in a kernel of this interpreter (a kernel spec written for the test, so a
``python3`` kernel of another environment on the machine cannot be picked up).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
#: notebook -> size for the fast test (each runs in ~5-25 s on the 2-core machine)
TINY = {
    "01-quickstart.py": 16,
    "02-selection-bias.py": 24,
    "03-nonlinearity.py": 4000,
    "04-survey-run.py": 48,
}
#: notebooks that simulate BDK galaxies from the shared COSMOS fits
NEEDS_SHARED_DATA = {"02-selection-bias.py"}
KERNEL = "mcalflow-notebook-test"


def test_every_notebook_has_a_tiny_size():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.py")) == sorted(TINY)


def _shared_data_present() -> bool:
    from mcalflow.sims.cosmos import SizeFluxKDE
    from mcalflow.sims.paths import SharedDataMissing

    try:
        SizeFluxKDE.cosmos()
    except SharedDataMissing:
        return False
    return True


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory) -> Path:
    """A Jupyter data dir holding a kernel spec for this interpreter."""
    pytest.importorskip("ipykernel")
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "mcalflow test", "language": "python"}))
    return root


def _execute(name: str, size: int | None, kernel_dir: Path, tmp_path: Path,
             monkeypatch) -> tuple[object, float]:
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    if name in NEEDS_SHARED_DATA and not _shared_data_present():
        pytest.skip(f"{name} needs the shared simulation data ($MCALFLOW_SHARED_DATA)")
    from jupyter_client.kernelspec import KernelSpecManager

    notebook = jupytext.read(NOTEBOOKS / name)
    assert notebook.metadata["kernelspec"]["name"] == "python3"
    if size is None:
        monkeypatch.delenv("MCALFLOW_NB_N", raising=False)
    else:
        monkeypatch.setenv("MCALFLOW_NB_N", str(size))
    monkeypatch.setenv("MCALFLOW_NB_WORK", str(tmp_path / "work"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")  # debugpy's frozen-module note
    specs = KernelSpecManager(kernel_dirs=[str(kernel_dir / "kernels")])
    from jupyter_client.manager import KernelManager

    # IPC sockets in a private directory: no kernel port open even on loopback
    manager = KernelManager(kernel_name=KERNEL, kernel_spec_manager=specs, transport="ipc",
                            connection_file=str(tmp_path / "kernel.json"))
    client = nbclient.NotebookClient(notebook, km=manager, timeout=1800,
                                     resources={"metadata": {"path": str(tmp_path)}})
    start = time.perf_counter()
    client.execute()
    return notebook, time.perf_counter() - start


def _outputs(notebook) -> tuple[str, int]:
    """All text the notebook printed, and the number of figures it drew."""
    text, figures = [], 0
    for cell in notebook.cells:
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                text.append(out["text"])
            data = out.get("data", {})
            text.append(data.get("text/plain", ""))
            figures += "image/png" in data
    return "".join(text), figures


#: what each notebook must show (printed text) and how many figures, at least
EXPECT = {
    "01-quickstart.py": (["true g1 = 0.02", "R ="], 2),
    "02-selection-bias.py": (["$ mcalflow sim bdk", "$ mcalflow run", "S/N > 19"], 1),
    "03-nonlinearity.py": (["alpha", "toy model", "image sims"], 1),
    "04-survey-run.py": (["dashboard", "merged", "patches"], 1),
}


def _check(name: str, notebook) -> None:
    if os.environ.get("MCALFLOW_NB_KEEP"):  # the executed notebook, for a look
        import nbformat

        nbformat.write(notebook, Path(os.environ["MCALFLOW_NB_KEEP"]) / f"{name[:-3]}.ipynb")
    text, figures = _outputs(notebook)
    words, min_figures = EXPECT[name]
    for word in words:
        assert word in text, f"{name}: {word!r} not in its output"
    assert figures >= min_figures, f"{name}: {figures} figures"
    assert "Traceback" not in text


@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_runs_at_tiny_size(name, kernel_dir, tmp_path, monkeypatch):
    notebook, seconds = _execute(name, TINY[name], kernel_dir, tmp_path, monkeypatch)
    _check(name, notebook)
    print(f"{name}: {seconds:.1f} s")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_runs_at_default_size(name, kernel_dir, tmp_path, monkeypatch):
    notebook, seconds = _execute(name, None, kernel_dir, tmp_path, monkeypatch)
    _check(name, notebook)
    print(f"{name}: {seconds:.1f} s")
