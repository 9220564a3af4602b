"""Config checks (config.py): render configs, shared overrides, the sampler settings."""

import pytest

from kpnerf_jax import KpnerfError, config
from kpnerf_jax.cli import main
from kpnerf_jax.config import render_config

from _helpers import PROPOSAL


def test_config_checks():
  with pytest.raises(KpnerfError, match="must be a multiple of log_every"):
    render_config("kpnerf", "tiny", log_every=50, ckpt_every=75)
  with pytest.raises(KpnerfError, match="change-ray-fraction must be in"):
    render_config("kpnerf", "tiny", change_ray_fraction=1.5)
  with pytest.raises(KpnerfError, match="keypoint-concentration must be non-negative"):
    render_config("kpnerf", "tiny", keypoint_concentration=-1.0)
  for model in ("nerf", "nerf_lowdim"):  # a keypoint loss on a model without keypoints is refused
    with pytest.raises(
      KpnerfError, match=f"keypoint-concentration acts on keypoints; model {model} has none"
    ):
      render_config(model, "tiny", keypoint_concentration=0.01)
  assert render_config("kpnerf_nolocal", "tiny", keypoint_separation=0.1).keypoint_separation == 0.1
  # Overrides meant for every model keep the keypoint losses for the keypoint models only.
  over = {"steps": 20, "keypoint_concentration": 0.01, "field_num_keypoints": 12}
  assert config.model_overrides("nerf", over) == {"steps": 20}
  assert config.model_overrides("kpnerf", over) == over
  assert config.shared_render_config("nerf", "tiny", over) == render_config(
    "nerf", "tiny", steps=20
  )
  assert config.shared_render_config("kpnerf_nolocal", "tiny", over).field.num_keypoints == 12
  # NeRF low dim keeps as many numbers as the keypoints: 3k.
  assert config.shared_render_config("nerf_lowdim", "tiny", over).field.lowdim_embed == 36
  assert config.shared_render_config("nerf_lowdim", "tiny", {"steps": 20}).field.lowdim_embed == 18
  assert (
    config.shared_render_config(
      "nerf_lowdim", "tiny", over | {"field_lowdim_embed": 8}
    ).field.lowdim_embed
    == 8
  )
  with pytest.raises(KpnerfError, match="num-keypoints counts keypoints; model nerf has none"):
    render_config("nerf", "tiny", field_num_keypoints=12)
  for bad in (0, 2.5):
    with pytest.raises(KpnerfError, match="num-keypoints must be a positive integer"):
      render_config("kpnerf", "tiny", field_num_keypoints=bad)
  with pytest.raises(
    KpnerfError, match="num-keypoints must be a positive integer"
  ):  # even where dropped
    config.shared_render_config("nerf", "tiny", {"field_num_keypoints": 0})
  with pytest.raises(KpnerfError, match="one stride per conv layer"):
    render_config("kpnerf", "tiny", field_encoder_features=(32, 32, 64, 64, 64))
  with pytest.raises(KpnerfError, match="unknown preset"):
    render_config("kpnerf", "huge")


def test_sampler_config_checks(tiny_dataset, tmp_path, capsys):
  """The paper preset samples hierarchically (the faithful configuration), 64 + 64 field points
  a ray; --sampler proposal there evaluates the field at 64. Settings that make no sense are
  refused in one line."""
  from kpnerf_jax.models.scene import points_per_ray

  paper = render_config("kpnerf", "paper")
  assert paper.field.sampler == "hierarchical"
  assert points_per_ray(paper.field) == {"field": 128, "proposal": 0}
  prop = render_config("kpnerf", "paper", field_sampler="proposal")
  assert points_per_ray(prop.field) == {"field": 64, "proposal": 64}
  for over, message in [
    ({"field_sampler": "importance"}, "unknown --sampler 'importance'"),
    ({"field_sampler": "proposal"}, "--sampler proposal evaluates the field only at the n_fine"),
    ({**PROPOSAL, "field_proposal_depth": 0}, "the proposal MLP needs a positive width and depth"),
    ({"field_proposal_width": 32}, "--proposal-width sizes the proposal MLP, which the hier"),
    ({"field_n_fine": -1}, "need n_samples > 0 and n_fine >= 0"),
  ]:
    with pytest.raises(KpnerfError, match=message):
      render_config("kpnerf", "tiny", **over)
  path, _ = tiny_dataset
  out = tmp_path / "p"
  assert (
    main(
      ["train-render", "--quiet", "--data", str(path), "--sampler", "proposal", "--out", str(out)]
    )
    == 2
  )
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "n_fine 0" in err, err
  assert not out.exists()


def test_mask_robot_needs_a_keypoint_encoder_and_no_moving_view_loss():
  assert render_config("kpnerf_robot", "tiny", field_mask_robot=True).field.mask_robot
  with pytest.raises(KpnerfError, match="--mask-robot hides the robot from a keypoint encoder"):
    render_config("nerf", "tiny", field_mask_robot=True)
  with pytest.raises(KpnerfError, match="moving camera's images of --multiview-consistency"):
    render_config("kpnerf", "tiny", field_mask_robot=True, multiview_consistency=0.1)
  # Given to every model, it reaches the keypoint models only.
  assert not config.shared_render_config(
    "nerf", "tiny", {"field_mask_robot": True}
  ).field.mask_robot


def test_keypoint_plane_needs_a_keypoint_encoder_and_no_depth_head_option():
  assert render_config("kpnerf_robot", "tiny", field_keypoint_plane=True).field.keypoint_plane
  with pytest.raises(KpnerfError, match="--keypoint-plane places a keypoint encoder's points"):
    render_config("nerf", "tiny", field_keypoint_plane=True)
  with pytest.raises(KpnerfError, match="no depth head for --depth-coords"):
    render_config("kpnerf", "tiny", field_keypoint_plane=True, field_depth_coords=True)
  with pytest.raises(KpnerfError, match="--keypoint-plane has no depth head"):
    render_config("kpnerf", "tiny", field_keypoint_plane=True, keypoint_surface=1.0)
  assert not config.shared_render_config(
    "nerf", "tiny", {"field_keypoint_plane": True}
  ).field.keypoint_plane


def test_data_config_reaches_its_nested_configs():
  """camera_*, render_*, explore_* overrides reach DataConfig's nested configs (`--hide` sets
  render_hidden); `hide` is the older name of render_hidden."""
  hidden = config.data_config("block", "tiny", render_hidden=("arm", "hand"))
  assert hidden.render.hidden == ("arm", "hand") and hidden.render.chunk == 16
  assert config.data_config("block", "tiny", hide=["arm", "hand"]) == hidden
  paper = config.data_config("door", "paper", explore_noise=0.5, camera_fovy_deg=40.0)
  assert (paper.explore.noise, paper.camera.fovy_deg, paper.render.chunk) == (0.5, 40.0, 256)
  with pytest.raises(KpnerfError, match="unknown RenderConfig field"):
    config.data_config("block", "tiny", render_hiden=("arm",))
