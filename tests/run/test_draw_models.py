"""``python -m run.draw`` checks the model before anything moves or is written: a method that
cannot predict from an exploration, or a model whose feature normaliser does not fit the
33-D feature, is refused with exit 2 and no run record."""

from __future__ import annotations

import json
import shutil
import types

import numpy as np
import pytest

from ka.cellconfig import SIM_CELL
from run.draw import DEFAULT_MODEL, cli
from run.record import EXIT_BAD_INPUT

LINE = ["--line-mm", "100", "--width-mm", "10"]


def _config(method: str, **extra) -> dict:
    """A config.json document (DATA_FORMAT.md §5) for ``method`` on the simulated cell."""
    from fit.model import package_version
    from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM

    return {
        "format": "ka.model/1",
        "method": method,
        "version": package_version(),
        "seed": 0,
        "bottle": json.loads(SIM_CELL.bottle.to_json()),
        "squeeze_profile": json.loads(SIM_CELL.squeeze_profile.to_json()),
        "flow_t_s": FLOW_T_S.tolist(),
        "widths_mm": STACKING_WIDTHS_MM.tolist(),
        **extra,
    }


def _model_dir(tmp_path, method: str):
    """A MODEL_DIR of a method with ``from_exploration = False``."""
    from fit.model import write_model_dir

    path = tmp_path / method
    if method == "simple":
        profile = json.loads(SIM_CELL.squeeze_profile.to_json())
        files = {"config.json": json.dumps(_config("simple", cell_profile=profile, squeezed_length_m=0.05))}
    elif method == "wf":
        files = {"config.json": json.dumps(_config("wf", q_over_r=1.0))}
    else:  # pp: the paper's MLPs on the viscometer reading and the fill (2 inputs), untrained
        import jax
        import jax.numpy as jnp

        from fit.baselines.paper_mlp import FittedMLP, PaperMLP, PaperModel, mlp_files
        from fit.data import Normaliser

        params = PaperMLP(18).init(jax.random.PRNGKey(0), jnp.zeros((1, 2), jnp.float32))
        flow = FittedMLP(params, Normaliser(np.zeros(2), np.ones(2)), Normaliser(np.zeros(18), np.ones(18)), 18)
        _, files = mlp_files("pp", PaperModel(flow, None), SIM_CELL.bottle, SIM_CELL.squeeze_profile, 0, epochs=0)
    write_model_dir(path, files)
    return path


@pytest.mark.parametrize("method", ["pp", "simple", "wf"])
@pytest.mark.parametrize("where", ["--sim", "--plan-only"])
def test_a_model_that_needs_more_than_the_exploration_is_refused(tmp_path, capsys, method, where):
    from fit.model import load_model

    model_dir = _model_dir(tmp_path, method)
    assert not load_model(model_dir).from_exploration
    runs, out = tmp_path / "runs", tmp_path / "plan.json"
    argv = [where, "--model", str(model_dir), *LINE, "--runs-dir", str(runs)]
    if where == "--plan-only":
        from ka.dataset import save_dataset
        from tests.ka.conftest import make_dataset

        save_dataset(make_dataset(), tmp_path / "data.h5")
        argv += ["--explore-from", f"{tmp_path / 'data.h5'}:t00000", "--out", str(out)]
    assert cli(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"a {method} model cannot predict from an exploration alone" in err and err.count("\n") == 1
    assert "--method greybox or paper-mlp" in err
    assert not runs.exists() and not out.exists() and not (tmp_path / "plan.png").exists()


def test_a_normaliser_of_the_wrong_length_is_refused_at_load(tmp_path, capsys):
    # §3.13: the loader (or run.draw's own check) refuses it; nothing explores.
    bad = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL, bad)
    doc = json.loads((bad / "config.json").read_text())
    doc["normaliser"] = {k: v[:-1] for k, v in doc["normaliser"].items()}
    (bad / "config.json").write_text(json.dumps(doc))
    runs = tmp_path / "runs"
    assert cli(["--sim", "--model", str(bad), *LINE, "--runs-dir", str(runs)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "normaliser" in err and "33" in err and err.count("\n") == 1
    assert not runs.exists()


def test_run_draw_checks_the_feature_length_itself(tmp_path, capsys, monkeypatch):
    # Whatever the loader checks: a model that cannot read a 33-D feature never explores.
    from fit import model as fit_model
    from fit.data import Normaliser

    short = Normaliser(np.zeros(32), np.ones(32))
    stub = types.SimpleNamespace(
        method="greybox",
        from_exploration=True,
        check_cell=lambda bottle, profile, allow_mismatch=False: None,
        feature_distance=lambda features: fit_model.rms_z_score(short, features),
    )
    monkeypatch.setattr(fit_model, "load_model", lambda path, method=None: stub)
    runs = tmp_path / "runs"
    assert cli(["--sim", *LINE, "--runs-dir", str(runs)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "feature of 33 entries, but the model's normaliser has 32" in err and err.count("\n") == 1
    assert not runs.exists()
