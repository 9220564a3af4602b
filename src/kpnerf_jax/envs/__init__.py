"""The simulated tasks: block pushing and door closing on MJX, cameras and the ray renderer."""

from kpnerf_jax.envs import block as _block  # noqa: F401  (registers 'block')
from kpnerf_jax.envs import door as _door  # noqa: F401  (registers 'door')
from kpnerf_jax.envs.base import Env, State, make_env
from kpnerf_jax.envs.camera import Camera, camera_matrices, sample_moving_pose
from kpnerf_jax.envs.raycast import GeomPoses, Image, Raycaster, raycaster

__all__ = [
  "Camera",
  "Env",
  "GeomPoses",
  "Image",
  "Raycaster",
  "State",
  "camera_matrices",
  "raycaster",
  "make_env",
  "sample_moving_pose",
]
