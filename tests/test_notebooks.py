"""The notebooks run end to end on the CPU at a small budget (their parameters cell is replaced by the
test's). The quickstart notebook's is CHECKPOINT_ARGS, so that its kernel loads checkpoint_reference's
compiled programs from the persistent cache."""
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
SMALL = 'SMALL = dict(num_envs=16, batch_size=512, eval_every=2048)\n'
# CHECKPOINT_ARGS as the notebook passes it (preset(algo, env=ENV, total_steps=TOTAL_STEPS, **SMALL), then
# run(cfg, hp, seeds=SEEDS, chunks=CHUNKS)); checkpoint_every and progress are the CLI's, not the program's
CHECKPOINT_SMALL = dict(num_envs=8, batch_size=256, num_batches=4, epochs=2, minibatches=4, eval_every=4096,
                        eval_episodes=2)
QUICKSTART = dict(ENV="cartpole", SEEDS=2, TOTAL_STEPS=32768, SMALL=CHECKPOINT_SMALL, CHUNKS=8, ALGOS=("gedisc",))
PARAMETERS = {
    "quickstart.ipynb": "".join(f"{k} = {v!r}\n" for k, v in QUICKSTART.items()),
    # one seed: 2 points × 1 seed is one run per host device (the layout the other tests use)
    "sweep_eps.ipynb": 'ENV = "inverted_pendulum"\nSEEDS = 1\nTOTAL_STEPS = 16384\n' + SMALL
                       + "EPS1 = [0.2, 0.4]\nEPS2 = [0.8]\nEPS_B = [0.0, 0.45]\nCHUNKS = 2\n",
}


def test_quickstart_parameters_are_the_checkpoint_reference_program():
    """The quickstart notebook's config, seeds and chunks are CHECKPOINT_ARGS's (its program is the fixture's)."""
    from gedisc_jax import preset
    from helpers import CHECKPOINT_ARGS, config_from_overrides

    cfg, hp, opts = config_from_overrides(CHECKPOINT_ARGS)
    (algo,) = QUICKSTART["ALGOS"]
    assert preset(algo, env=QUICKSTART["ENV"], total_steps=QUICKSTART["TOTAL_STEPS"], **CHECKPOINT_SMALL) == (cfg, hp)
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
