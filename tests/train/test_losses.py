"""The train-render loss as a table (train/losses.py): on one batch of every recipe and model, the
same loss, stats and gradients as the loss before the table (_loss_before.py, commit f3a8128);
the table holds every weight of config.KEYPOINT_LOSSES."""

import jax
import numpy as np
import pytest

from kpnerf_jax.config import KEYPOINT_LOSSES, render_config
from kpnerf_jax.data import store
from kpnerf_jax.recipes import RECIPES, render_config_of
from kpnerf_jax.train import losses
from kpnerf_jax.train import render as train_lib

import _loss_before
from _helpers import PROPOSAL, SMALL

# Stats the table names after their terms' weights (the old key -> the new), and the terms' values
# the old loss did not log.
RENAMED = {
  "train/kp_separation": "train/keypoint_separation",
  "train/multiview_gap": "train/multiview_consistency",
}
ADDED = {"train/keypoint_concentration", "train/keypoint_surface"}

# The terms no recipe sets, on top of the recipes' (a model cannot have them all: multi-view
# consistency refuses mask_robot, and keypoint_surface the planar keypoints).
TEMPORAL = dict(keypoint_separation=0.3, temporal_separation=0.5, temporal_slowness=20.0)
CASES = {
  **{f"recipe {name}": (name, "tiny", {}) for name in RECIPES},
  # bound-block and the temporal terms: seven terms, the mask_robot ones among them.
  "bound-block + temporal": ("bound-block", "tiny", TEMPORAL),
  "multiview + surface": (
    None,
    "tiny",
    dict(
      model="kpnerf_robot",
      window=2,
      multiview_consistency=0.7,
      keypoint_surface=10.0,
      keypoint_concentration=0.1,
      **TEMPORAL,
    ),
  ),
  "surface on the robot mask": (
    None,
    "tiny",
    dict(model="kpnerf_robot", field_mask_robot=True, window=2, keypoint_surface=10.0),
  ),
  "paper preset (coarse and fine)": ("paper", "paper", dict(field_n_fine=8)),
  "proposal sampler": ("paper", "tiny", PROPOSAL),
  **{
    model: (None, "tiny", dict(model=model)) for model in ("kpnerf_nolocal", "nerf", "nerf_lowdim")
  },
}
FAST = "bound-block + temporal"  # the most terms of one model


def _config(recipe, preset, over):
  over = {**SMALL, **over}
  window = over.get("window", RECIPES[recipe].settings(preset).get("window", 1) if recipe else 1)
  over["frames_per_step"] = max(over["frames_per_step"], window)
  if recipe is None:
    return render_config(over.pop("model"), preset, **over)
  return render_config_of(recipe, preset, **over)


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
  return store.load(tiny_dataset[0])


def test_the_table_holds_every_keypoint_loss():
  assert set(losses.TERMS) == set(KEYPOINT_LOSSES)
  assert all(term.name == name for name, term in losses.TERMS.items())


@pytest.mark.parametrize(
  "case", [pytest.param(c, marks=() if c == FAST else pytest.mark.slow) for c in CASES]
)
def test_the_table_gives_the_loss_before_it(dataset, case):
  """The loss, its stats (renamed keys mapped) and its gradients, before and after the table, to
  float rounding, at step 0 and at the last step (after a late term's start)."""
  cfg = _config(*CASES[case])
  data = train_lib.render_data(dataset, "train", window=cfg.window, mask_robot=cfg.field.mask_robot)
  model = train_lib.build_model(cfg, dataset.meta)
  tx = train_lib.make_optimizer(cfg)
  size = dataset.meta["image_size"]
  params = train_lib.initial_state(model, cfg, tx, size, data.K_fixed, data.c2w_fixed).params
  batch = jax.jit(train_lib.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), data, cfg)
  new = jax.value_and_grad(train_lib.make_loss(model, cfg), has_aux=True)
  old = jax.value_and_grad(_loss_before.make_loss(model, cfg), has_aux=True)
  both = jax.jit(lambda *a: (new(*a), old(*a)))  # one compile for the two
  terms = [n for n in losses.TERMS if getattr(cfg, n) > 0]
  assert case != FAST or len(terms) == 7
  for step in (0, cfg.steps - 1):
    ((loss, stats), grads), ((loss0, stats0), grads0) = both(
      params, batch, jax.random.PRNGKey(1), data, step
    )
    np.testing.assert_allclose(float(loss), float(loss0), rtol=1e-6)
    stats0 = {RENAMED.get(k, k): v for k, v in stats0.items()}
    assert set(stats) == set(stats0) | {f"train/{n}" for n in terms}
    assert set(stats) - set(stats0) <= ADDED
    for key in stats0:
      np.testing.assert_allclose(float(stats[key]), float(stats0[key]), rtol=1e-6, err_msg=key)
    leaves, leaves0 = jax.tree.leaves_with_path(grads), jax.tree.leaves(grads0)
    assert len(leaves) == len(leaves0)
    for (path, g), g0 in zip(leaves, leaves0):
      scale = float(np.abs(np.asarray(g0)).max())
      np.testing.assert_allclose(
        np.asarray(g), np.asarray(g0), rtol=1e-6, atol=1e-6 * scale, err_msg=str(path)
      )
