"""swil_jax: Sliced Wasserstein Imitation Learning on Brax/MJX, compiled end to end."""

__version__ = "0.1.0"

# Before brax or mujoco.mjx is imported: drop exactly their known-harmless noise (the
# "Failed to import warp" lines, brax's "not actively being maintained" warning).
from swil_jax import thirdparty_noise as _thirdparty_noise  # noqa: E402

_thirdparty_noise.install()
