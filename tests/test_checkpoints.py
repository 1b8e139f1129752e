"""Checkpoints: periodic keep-N, best-by-metric, restore of state and extra, step lookup."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
from flax.training import train_state

from hdgt_jax.checkpoints import Checkpoints, DamagedCheckpointError


def abstract_like(tree):
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _state(value: float) -> train_state.TrainState:
    params = {"w": jnp.full((3, 2), value), "b": jnp.arange(2.0)}
    return train_state.TrainState.create(apply_fn=None, params=params, tx=optax.adam(1e-3))


def _extra(step: int) -> dict:
    return {"step": step, "rng": [1, 2], "epoch": 0, "index_in_epoch": step}


def test_periodic_keeps_the_last_n_and_restores_state_and_extra(tmp_path):
    ckpts = Checkpoints(str(tmp_path), keep=2)
    for step in (1, 2, 3):
        ckpts.save(step, _state(float(step)).replace(step=step), _extra(step))
    ckpts.wait()
    assert ckpts.periodic.all_steps() == [2, 3]
    assert ckpts.latest_step() == 3
    state, extra, step = ckpts.restore("latest", abstract_like(_state(0.0)))
    assert step == 3 and extra == _extra(3)
    assert int(state.step) == 3
    np.testing.assert_array_equal(state.params["w"], np.full((3, 2), 3.0))
    # The optimizer state comes back with the same structure.
    assert jax.tree.structure(state.opt_state) == jax.tree.structure(_state(0.0).opt_state)
    ckpts.close()


def test_best_keeps_only_the_lowest_metric(tmp_path):
    ckpts = Checkpoints(str(tmp_path), keep=1, best_metric="minFDE")
    assert ckpts.best_value() is None
    assert ckpts.save_if_best(10, _state(1.0), _extra(10), {"minFDE": 2.0})
    assert not ckpts.save_if_best(20, _state(2.0), _extra(20), {"minFDE": 3.0})
    assert ckpts.save_if_best(30, _state(3.0), _extra(30), {"minFDE": 1.5})
    assert not ckpts.save_if_best(40, _state(4.0), _extra(40), {"minFDE": float("nan")})
    ckpts.wait()
    assert ckpts.best.all_steps() == [30]
    assert ckpts.best_value() == pytest.approx(1.5)
    state, _, step = ckpts.restore("best", abstract_like(_state(0.0)))
    assert step == 30
    np.testing.assert_array_equal(state.params["w"], np.full((3, 2), 3.0))
    ckpts.close()
    # A new manager on the same directory (a resumed run) knows the best value.
    reopened = Checkpoints(str(tmp_path), keep=1, best_metric="minFDE")
    assert reopened.best_value() == pytest.approx(1.5)
    assert not reopened.save_if_best(50, _state(5.0), _extra(50), {"minFDE": 1.6})
    reopened.close()


def test_restore_by_step_and_clear_errors(tmp_path):
    ckpts = Checkpoints(str(tmp_path), keep=3)
    with pytest.raises(ValueError, match="no checkpoint in"):
        ckpts.resolve("latest")
    with pytest.raises(ValueError, match="no best checkpoint"):
        ckpts.resolve("best")
    ckpts.save(5, _state(5.0), _extra(5))
    ckpts.wait()
    _, _, step = ckpts.restore("5", abstract_like(_state(0.0)))
    assert step == 5
    with pytest.raises(ValueError, match=r"no checkpoint at step 6 .*available: \[5\]"):
        ckpts.resolve(6)
    with pytest.raises(ValueError, match="expected 'latest', 'best' or a step number"):
        ckpts.resolve("newest")
    ckpts.close()


def test_restoring_into_another_tree_is_a_clear_error(tmp_path):
    ckpts = Checkpoints(str(tmp_path), keep=1)
    ckpts.save(1, _state(1.0), _extra(1))
    ckpts.wait()
    other = train_state.TrainState.create(
        apply_fn=None,
        params={"w": jnp.zeros((3, 2)), "extra_layer": jnp.zeros(4)},
        tx=optax.adam(1e-3),
    )
    with pytest.raises(ValueError, match=r"periodic/1 does not fit the train state built") as e:
        ckpts.restore("latest", abstract_like(other))
    assert not isinstance(e.value, DamagedCheckpointError)
    assert "another model" in str(e.value) and "params/extra_layer" in str(e.value)
    ckpts.close()


def _damage(step_dir, how: str) -> None:
    if how == "metadata_deleted":
        (step_dir / "state" / "_METADATA").unlink()
    elif how == "metadata_truncated":
        path = step_dir / "state" / "_METADATA"
        path.write_bytes(path.read_bytes()[:40])
    else:  # the array data files
        for path in (step_dir / "state").rglob("*"):
            if path.is_file() and path.parent.name == "d":
                path.write_bytes(path.read_bytes()[:8])


@pytest.mark.parametrize("how", ["metadata_deleted", "metadata_truncated", "data_truncated"])
def test_a_damaged_checkpoint_is_not_called_another_model_and_resume_falls_back(tmp_path, how):
    ckpts = Checkpoints(str(tmp_path), keep=3)
    for step in (1, 2):
        ckpts.save(step, _state(float(step)).replace(step=step), _extra(step))
    ckpts.wait()
    _damage(tmp_path / "periodic" / "2", how)
    with pytest.raises(DamagedCheckpointError, match="periodic/2 cannot be read") as error:
        ckpts.restore("latest", abstract_like(_state(0.0)))
    assert "another model" not in str(error.value)
    assert "Readable checkpoints: step 1" in str(error.value)
    state, extra, step = ckpts.restore_newest_intact(abstract_like(_state(0.0)))
    assert step == 1 and extra == _extra(1)
    np.testing.assert_array_equal(state.params["w"], np.full((3, 2), 1.0))
    assert ckpts.periodic.all_steps() == [1]
    (moved,) = (tmp_path / "damaged").iterdir()
    assert moved.name.startswith("periodic_2_") and (moved / "state").is_dir()
    ckpts.close()


def test_no_readable_checkpoint_is_an_error_naming_each(tmp_path):
    ckpts = Checkpoints(str(tmp_path), keep=3)
    ckpts.save(1, _state(1.0).replace(step=1), _extra(1))
    ckpts.wait()
    _damage(tmp_path / "periodic" / "1", "metadata_deleted")
    with pytest.raises(DamagedCheckpointError, match="no periodic checkpoint .* can be read"):
        ckpts.restore_newest_intact(abstract_like(_state(0.0)))
    ckpts.close()
