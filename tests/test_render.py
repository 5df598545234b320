"""Tests for swil_jax.render.

Frames are rendered in a subprocess: MuJoCo binds its OpenGL backend when it is
first imported, and by now brax (imported by other test modules) has imported it
with whatever MUJOCO_GL was; the subprocess lets swil_jax.render pick egl/osmesa.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from swil_jax import render

# inverted_pendulum, constant action +1 from the reset state of key(0) for 2
# steps (3 frames): the force pushes the cart to +x, so qpos[0] (cart x) increases.
_THREE_FRAMES = """
import json, sys
import jax, jax.numpy as jnp
from swil_jax import config, render, rollout
env = rollout.make_env(config.EnvConfig(name="inverted_pendulum", backend="positional"))
path, traj = render.render_policy(env, lambda obs: jnp.ones((1,)), sys.argv[1],
                                  key=jax.random.key(0), steps=2, width=160, height=120)
print(json.dumps({"q": traj.q.tolist(), "reward": traj.reward.tolist(),
                  "gl": __import__("os").environ.get("MUJOCO_GL")}))
"""


def _frames(path):
  im = Image.open(path)
  frames = []
  for i in range(im.n_frames):
    im.seek(i)
    frames.append(np.asarray(im.convert("RGB")))
  return frames, im


@pytest.fixture(scope="module")
def gl():
  backend = os.environ.get("MUJOCO_GL") or render.detect_gl_backend()
  if backend is None:
    pytest.skip("no OpenGL backend renders here (tried egl, osmesa, glfw): install Mesa's EGL "
                "or libosmesa6")
  return backend


def _env_for_subprocess(backend):
  return dict(os.environ, JAX_PLATFORMS="cpu", MUJOCO_GL=backend)


def test_frame_stride():
  assert render.frame_stride(0.02) == 1    # inverted_pendulum: 50 fps, all frames
  assert render.frame_stride(0.01) == 2    # 100 fps -> every 2nd, 50 fps
  assert render.frame_stride(0.008) == 3   # hopper: 125 fps -> every 3rd, 41.7 fps
  assert render.frame_stride(0.05) == 1


def test_gif_round_trip(tmp_path):
  # Three solid frames in colours a GIF palette holds exactly.
  colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
  frames = np.stack([np.full((6, 8, 3), c, np.uint8) for c in colours])
  path = render.write_video(frames, tmp_path / "sub" / "x.gif", fps=20.0)
  back, im = _frames(path)
  assert len(back) == 3 and im.size == (8, 6)
  for got, c in zip(back, colours):
    assert np.all(got == np.array(c, np.uint8))
  assert im.info["duration"] == 50   # 1000 / 20 fps


def test_mp4_needs_ffmpeg(tmp_path):
  frames = np.zeros((2, 16, 16, 3), np.uint8)
  if render.has_ffmpeg():
    path = render.write_video(frames, tmp_path / "x.mp4", fps=10.0)
    assert path.stat().st_size > 0
  else:
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
      render.write_video(frames, tmp_path / "x.mp4", fps=10.0)


def test_write_video_bad_input(tmp_path):
  frames = np.zeros((2, 4, 4, 3), np.uint8)
  with pytest.raises(ValueError, match=r"must end in \.mp4 or \.gif"):
    render.write_video(frames, tmp_path / "x.avi", fps=10.0)
  with pytest.raises(ValueError, match=r"uint8 \[F, H, W, 3\].*float32\[2, 4, 4, 3\]"):
    render.write_video(frames.astype(np.float32), tmp_path / "x.gif", fps=10.0)
  with pytest.raises(ValueError, match="fps must be > 0"):
    render.write_video(frames, tmp_path / "x.gif", fps=0.0)


def test_render_three_frames(tmp_path, gl):
  out = tmp_path / "ip.gif"
  res = subprocess.run([sys.executable, "-c", _THREE_FRAMES, str(out)], capture_output=True,
                       text=True, env=_env_for_subprocess(gl), timeout=600)
  assert res.returncode == 0, res.stderr[-3000:]
  info = json.loads(res.stdout.strip().splitlines()[-1])
  q = np.array(info["q"])
  assert q.shape == (3, 2)                  # reset state + 2 steps; nq = 2 (cart, hinge)
  assert q[1, 0] > q[0, 0] and q[2, 0] > q[1, 0]
  assert info["reward"] == [1.0, 1.0]        # alive bonus, pole still up
  assert out.is_file() and out.stat().st_size > 0
  frames, im = _frames(out)
  assert len(frames) == 3 and im.size == (160, 120)
  for a, b in zip(frames[:-1], frames[1:]):
    assert np.any(a != b), "consecutive frames are identical"
  assert all(f.std() > 0 for f in frames)   # not blank


def test_cli_on_trained_run(tmp_path, tmp_path_factory, gl):
  from test_policy import tiny_run_dir
  run_dir = tiny_run_dir(tmp_path_factory)
  out = tmp_path / "cli.gif"
  res = subprocess.run(
      [sys.executable, "-m", "swil_jax.render", str(run_dir), "--seed-index", "1", "--steps",
       "5", "--out", str(out), "--width", "64", "--height", "48", "--keep-going"],
      capture_output=True, text=True, env=_env_for_subprocess(gl), timeout=600)
  assert res.returncode == 0, res.stderr[-3000:]
  # inverted_pendulum's reward is 1 per step (alive bonus): return 5 over 5 steps.
  assert res.stdout.strip().splitlines()[-1] == f"{out}: 6 states, 5 steps, return 5.00"
  frames, im = _frames(out)
  assert len(frames) == 6 and im.size == (64, 48)


def test_cli_bad_seed_index_exits_2(tmp_path, tmp_path_factory, capsys):
  # In this process: the seed index is checked before anything is rendered (no GL).
  from test_policy import tiny_run_dir
  run_dir = tiny_run_dir(tmp_path_factory)
  with pytest.raises(SystemExit) as e:
    render.main([str(run_dir), "--seed-index", "7", "--out", str(tmp_path / "no.gif")])
  assert e.value.code == 2 and "seed_index must be an int in [0, 2)" in capsys.readouterr().err
  assert not (tmp_path / "no.gif").exists()


@pytest.fixture(scope="module")
def pendulum():
  from swil_jax import config, rollout
  return rollout.make_env(config.EnvConfig(name="inverted_pendulum", backend="positional"))


def _push(obs):
  """A constant force: the pole falls (|angle| > 0.2)."""
  import jax.numpy as jnp
  return jnp.ones((1,))


def _full_push_rollout(pendulum):
  """100 steps of `_push` from the reset state of key(0), past the fall: one compiled
  rollout (render's rollout cache holds it per env, policy function and length) for the
  two tests below."""
  import jax
  return render.rollout_trajectory(pendulum, _push, jax.random.key(0), steps=100,
                                   stop_at_done=False)


def test_rollout_stops_at_done(pendulum):
  import jax
  push = _push
  full = _full_push_rollout(pendulum)
  assert full.q.shape == (101, 2) and full.qd.shape == (101, 2) and full.done.shape == (100,)
  assert full.done.any()
  k = int(np.argmax(full.done > 0))          # the step on which the pole fell
  assert np.abs(full.q[k + 1, 1]) > 0.2 and np.all(np.abs(full.q[1:k + 1, 1]) <= 0.2)
  cut = render.rollout_trajectory(pendulum, push, jax.random.key(0), steps=100)
  assert cut.done.shape == (k + 1,) and cut.done[-1] == 1 and not cut.done[:-1].any()
  np.testing.assert_array_equal(cut.q, full.q[:k + 2])
  np.testing.assert_array_equal(cut.reward, full.reward[:k + 1])
  with pytest.raises(ValueError, match="steps and action_repeat must be >= 1"):
    render.rollout_trajectory(pendulum, push, jax.random.key(0), steps=0)


def test_action_repeat_applies_each_action_repeatedly(pendulum):
  import jax
  one = _full_push_rollout(pendulum)   # action repeat 1
  two = render.rollout_trajectory(pendulum, _push, jax.random.key(0), steps=2, action_repeat=2,
                                  stop_at_done=False)
  # A constant action: 2 policy steps of repeat 2 == 4 base steps, every 2nd state.
  assert two.q.shape == (3, 2)
  np.testing.assert_allclose(two.q, one.q[:5:2], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(two.qd, one.qd[:5:2], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(two.reward, [2.0, 2.0])
  np.testing.assert_allclose(two.reward, one.reward[:4].reshape(2, 2).sum(1))


def test_render_frames_bad_input(pendulum):
  model = pendulum.unwrapped.sys.mj_model
  q = np.zeros((2, model.nq))
  with pytest.raises(ValueError, match=r"q must be \[F, nq=2\] and qd \[F, nv=2\]"):
    render.render_frames(model, q, np.zeros((3, model.nv)))
  with pytest.raises(ValueError, match="exceeds the model's offscreen buffer"):
    render.render_frames(model, q, q, width=4000, height=10)
  with pytest.raises(ValueError, match="unknown camera 'track'"):
    render.render_frames(model, q, q, camera="track")   # inverted_pendulum has no cameras
  with pytest.raises(ValueError, match="camera index 3 out of range"):
    render.render_frames(model, q, q, camera=3)
