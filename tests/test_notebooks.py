"""The notebooks run end to end on the CPU at a small budget (their parameters cell is replaced by the
test's, with a config another test compiles too, so that the programs come from the persistent cache)."""
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from helpers import CARTPOLE_TINY

ROOT = Path(__file__).resolve().parents[1]
SMALL = 'SMALL = dict(num_envs=16, batch_size=512, eval_every=2048)\n'
# CARTPOLE_TINY but its env and total_steps, which the sweep notebook passes on their own
TINY = {k: v for k, v in CARTPOLE_TINY.items() if k not in ("env", "total_steps")}
PARAMETERS = {
    # GEDISC_SMALL with 2 seeds: the session's gedisc_small_run program
    "quickstart.ipynb": 'ENV = "inverted_pendulum"\nSEEDS = 2\nTOTAL_STEPS = 16384\n' + SMALL
                        + 'CHUNKS = 2\nALGOS = ("gedisc",)\n',
    # both sweeps are 2 points × 1 seed of tiny CartPole in 2 chunks: test_sweep's small_sweep program
    "sweep_eps.ipynb": f'ENV = "cartpole"\nSEEDS = 1\nTOTAL_STEPS = {CARTPOLE_TINY["total_steps"]}\n'
                       f'SMALL = {TINY!r}\n'
                       "EPS1 = [0.2, 0.4]\nEPS2 = [0.8]\nEPS_B = [0.0, 0.45]\nCHUNKS = 2\n",
}


@pytest.mark.parametrize("name", sorted(PARAMETERS))
def test_notebook_runs_end_to_end(name, tmp_path, request):
    if name == "quickstart.ipynb":  # its program into the persistent cache first, for the notebook's kernel
        request.getfixturevalue("gedisc_small_run")
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    params = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(params) == 1, "each notebook has one cell tagged 'parameters'"
    params[0].source = PARAMETERS[name]
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "outputs are not committed"
    os.environ.setdefault("PYTHONPATH", str(ROOT))
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2, "the plots are drawn inline"
