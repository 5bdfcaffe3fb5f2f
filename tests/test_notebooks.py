"""The notebooks run end to end on the CPU at a small budget (their parameters cell is replaced by the
test's). Each uses a config another test compiles too, so that its kernel loads the compiled programs from the
persistent cache: the quickstart's is CHECKPOINT_ARGS (checkpoint_reference), the sweep's test_sweep's small_sweep."""
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from helpers import CARTPOLE_TINY, CHECKPOINT_CONFIG

ROOT = Path(__file__).resolve().parents[1]


def _notebook_keys(config: dict) -> dict:
    """A config but its env and total_steps, which the notebooks pass on their own (``SMALL``)."""
    return {k: v for k, v in config.items() if k not in ("env", "total_steps")}


# CHECKPOINT_ARGS as the notebook passes it (preset(algo, env=ENV, total_steps=TOTAL_STEPS, **SMALL), then
# run(cfg, hp, seeds=SEEDS, chunks=CHUNKS)); checkpoint_every and progress are the CLI's, not the program's
QUICKSTART = dict(ENV=CHECKPOINT_CONFIG["env"], SEEDS=2, TOTAL_STEPS=CHECKPOINT_CONFIG["total_steps"],
                  SMALL=_notebook_keys(CHECKPOINT_CONFIG), CHUNKS=8, ALGOS=("gedisc",))
PARAMETERS = {
    "quickstart.ipynb": "".join(f"{k} = {v!r}\n" for k, v in QUICKSTART.items()),
    # both sweeps are 2 points × 1 seed of tiny CartPole in 2 chunks: test_sweep's small_sweep program
    "sweep_eps.ipynb": f'ENV = {CARTPOLE_TINY["env"]!r}\nSEEDS = 1\nTOTAL_STEPS = {CARTPOLE_TINY["total_steps"]}\n'
                       f'SMALL = {_notebook_keys(CARTPOLE_TINY)!r}\n'
                       "EPS1 = [0.2, 0.4]\nEPS2 = [0.8]\nEPS_B = [0.0, 0.45]\nCHUNKS = 2\n",
}


def test_quickstart_parameters_are_the_checkpoint_reference_program():
    """The quickstart notebook's config, seeds and chunks are CHECKPOINT_ARGS's (its program is the fixture's)."""
    from gedisc_jax import preset
    from helpers import CHECKPOINT_ARGS, config_from_overrides

    cfg, hp, opts = config_from_overrides(CHECKPOINT_ARGS)
    (algo,) = QUICKSTART["ALGOS"]
    assert preset(algo, env=QUICKSTART["ENV"], total_steps=QUICKSTART["TOTAL_STEPS"], **QUICKSTART["SMALL"]) == (cfg, hp)
    assert (QUICKSTART["SEEDS"], 0, QUICKSTART["CHUNKS"]) == (opts["seeds"], opts["seed"], opts["chunks"])


@pytest.mark.parametrize("name", sorted(PARAMETERS))
def test_notebook_runs_end_to_end(name, tmp_path, checkpoint_reference):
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
