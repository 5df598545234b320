"""The CLI's documentation: every config field's help text, allowed values and bounds
live in its dataclass metadata (swil_jax/config.py); `--help` and README's config table are
generated from it (swil_jax/configdocs.py), validation.validate checks it, and a bad choice
is one line, exit 2, before any env is built."""
import dataclasses
import difflib
from pathlib import Path

import pytest

from swil_jax import cli
from swil_jax import config
from swil_jax import configdocs
from swil_jax import train
from swil_jax import validation

README = Path(__file__).resolve().parent.parent / "README.md"

# The tuples validate() checks, by field: the metadata must hold these very objects.
CHOICE_LISTS = {
    "env.name": config.ENV_NAMES, "env.backend": config.BACKENDS,
    "disc.activation": config.ACTIVATIONS, "disc.loss": config.DISC_LOSSES,
    "disc.expert_label": config.EXPERT_LABELS, "reward.space": config.SPACES,
    "reward.rule": config.REWARD_RULES, "reward.form": config.REWARD_FORMS,
    "reward.atom_weight": config.ATOM_WEIGHTS, "baselines.dac_reward": config.DAC_REWARDS,
    "bc.loss": config.BC_LOSSES, "algo": config.ALGORITHMS, "sac.policy_std": config.POLICY_STDS,
    "prefill_actions": config.PREFILL_ACTIONS,
}


def _words(text: str) -> str:
  return " ".join(text.split())


def _main(capsys, *argv) -> tuple[int, str, str]:
  """In-process CLI: (exit code, stdout, stderr)."""
  try:
    code = cli.main([str(a) for a in argv])
  except SystemExit as e:
    code = e.code
  out = capsys.readouterr()
  return code, out.out, out.err


@pytest.fixture
def no_env(monkeypatch):
  """Building an env is an error: a config error must come before it."""
  def boom(*a, **k):
    raise AssertionError("the env was built before the config error")
  monkeypatch.setattr(train.rollout, "make_env", boom)


def test_every_field_has_help_and_its_choices_are_the_lists_validate_checks():
  leaves = config.leaf_fields(config.TrainConfig())
  assert len(leaves) == len(configdocs.flag_docs()) > 80
  for leaf in leaves:
    assert leaf.field.metadata.get("help", "").strip(), f"{leaf.name} has no help text"
  with_choices = {leaf.name: leaf.field.metadata["choices"] for leaf in leaves
                  if "choices" in leaf.field.metadata}
  assert with_choices.keys() == CHOICE_LISTS.keys()
  for name, choices in with_choices.items():
    assert choices is CHOICE_LISTS[name], name   # the same object, not a copy
  from swil_jax import sac
  from swil_jax.learners import bc
  from swil_jax.rewards import baselines
  assert baselines.DAC_REWARDS is config.DAC_REWARDS and bc.BC_LOSSES is config.BC_LOSSES
  assert sac.POLICY_STDS is config.POLICY_STDS


def test_help_lists_every_flag_with_its_meaning_values_and_default(capsys):
  code, out, _ = _main(capsys, "--help")
  assert code == 0 and out.startswith("usage: python -m swil_jax.train")
  text = _words(out)
  for doc in configdocs.flag_docs():
    metavar = cli.flag_metavar(doc)
    bounds = f"; {doc.bounds}" if doc.bounds else ""
    assert f"--{doc.name} {metavar} {_words(doc.help)} (default {doc.default}{bounds})" in text, \
        doc.name
    if doc.choices is not None:
      assert metavar == "{" + ",".join(map(str, doc.choices)) + "}"
    if doc.alias:
      assert f"--{doc.alias} {metavar} same as --{doc.name}" in text
  # Real strings, not the generator's own output.
  assert ("--algo {airl,bc,dac,gail,gail-ppo,gail-sn,pwil,sac,swil} the algorithm: airl "
          "(AIRL on SAC)") in text
  after_algo = text[text.index("--algo {"):].split("}")[0]
  for algo in ("swil", "sac", "dac", "gail", "gail-sn", "airl", "pwil", "gail-ppo", "bc"):
    assert algo in after_algo.split("{")[1].split(","), algo
  assert "(default swil)" in text
  assert "--reward.form {replacement,transport,potential} replacement: minus" in text
  assert "--reward.standardize {true,false} measure each slice" in text
  assert "--reward.atom_weight {unit,1/n}" in text
  assert "--disc.expert_label {0,1}" in text
  assert "--env {ant,halfcheetah,hopper,humanoid,walker2d,inverted_pendulum," in text
  assert "--backend {mjx,positional,generalized,spring} same as --env.backend" in text
  assert "--sac.alpha_lr FLOAT|none" in text and "--sac.policy_hidden INT,INT,..." in text
  assert ("--num_envs INT|none parallel envs; none: the env's own (128 for ant, halfcheetah, "
          "hopper, walker2d; 16 for humanoid; 1 for the others) (default none; >= 1)") in text
  assert "--sac.tau FLOAT Polyak rate of the target critics (default 0.005; in (0, 1])" in text
  assert "--learning_starts INT env steps of the prefill (prefill_actions) before learning " \
      "(default 5000; >= 0)" in text
  assert "--shard_seeds {true,false} split the seed axis over all devices when seeds % devices" \
      in text
  assert "--preset {fast,authors,max-sw,cpu,probe}" in text


def test_flag_names_are_the_field_names():
  """The flags are exactly `--` + each dotted field name (underscores kept), plus the short
  --env/--backend and the CLI's own flags."""
  flags = {s for a in cli.build_parser()._actions for s in a.option_strings}
  fields = {"--" + leaf.name for leaf in config.leaf_fields(config.TrainConfig())}
  own = {"-h", "--help", "--env", "--backend", "--preset", "--seeds", "--out", "--resume",
         "--config", "--wandb", "--no-progress", "--distributed", "--controls", "--cpu-devices",
         "--compile-cache", "--no-compile-cache", "--compile-ahead"}
  assert flags == fields | own
  assert {"--reward.scale", "--sac.alpha_lr", "--env.episode_length", "--num_envs",
          "--reward.form", "--reward.standardize", "--baselines.dac_reward"} <= flags
  ns = cli.build_parser().parse_args(["--sac.alpha_lr", "none", "--disc.hidden", "64,32",
                                        "--reward.standardize", "true", "--env", "reacher"])
  cfg = cli.config_from_args(ns)
  assert (cfg.sac.alpha_lr, cfg.disc.hidden, cfg.reward.standardize, cfg.env.name) == (
      None, (64, 32), True, "reacher")


@pytest.mark.parametrize("argv, message", [
    (["--algo", "nope"],
     "unknown algo 'nope'; valid: airl, bc, dac, gail, gail-ppo, gail-sn, pwil, sac, swil"),
    (["--reward.form", "nope"],
     "unknown reward.form 'nope'; valid: replacement, transport, potential"),
    (["--env", "pong"], "unknown env 'pong'; valid: ant, halfcheetah, hopper, humanoid, walker2d, "
                        "inverted_pendulum, inverted_double_pendulum, reacher, point_goal"),
    (["--env.backend", "warp9"], "unknown backend 'warp9'; valid: mjx, positional, generalized, "
                                 "spring"),
    (["--disc.expert_label", "2"], "disc.expert_label must be 0 or 1, got 2"),
    (["--reward.atom_weight", "1/m"], "unknown reward.atom_weight '1/m'; valid: unit, 1/n"),
    (["--baselines.dac_reward", "tanh"],
     "unknown baselines.dac_reward 'tanh'; valid: logit, softplus"),
    (["--bc.loss", "l1"], "unknown bc.loss 'l1'; valid: mse, nll"),
])
def test_a_bad_choice_is_one_line_exit_2_before_the_env_is_built(capsys, no_env, argv, message):
  code, _, err = _main(capsys, *argv)
  assert (code, err) == (2, f"error: {message}\n")


def test_every_choice_field_rejects_a_value_outside_its_choices(capsys, no_env):
  for doc in configdocs.flag_docs():
    if doc.choices is None:
      continue
    bad = "nope" if isinstance(doc.choices[0], str) else "7"
    code, _, err = _main(capsys, "--" + doc.name, bad)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, (doc.name, err)
    assert (doc.alias or doc.name) in err and all(str(c) in err for c in doc.choices), err


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "x"], "argument --seeds: invalid int value: 'x'"),
    (["--nope", "1"], "unrecognized arguments: --nope 1"),
    (["--env.name"], "argument --env.name: expected one argument"),
])
def test_argparse_errors_are_one_line_too(capsys, argv, message):
  code, _, err = _main(capsys, *argv)
  assert (code, err) == (2, f"error: {message} (see python -m swil_jax.train --help)\n")


def test_readme_config_table_is_current():
  text = README.read_text()
  start, end = text.find(configdocs.README_START), text.find(configdocs.README_END)
  assert 0 <= start < end, (f"README.md lacks the {configdocs.README_START} / "
                            f"{configdocs.README_END} markers")
  have = text[start + len(configdocs.README_START):end].strip("\n").splitlines()
  want = configdocs.markdown_table().strip("\n").splitlines()
  diff = "\n".join(difflib.unified_diff(have, want, "README.md", "generated", lineterm="", n=0))
  assert have == want, (f"README.md's config table differs from the field metadata in "
                        f"swil_jax/config.py; regenerate it with: {configdocs.README_COMMAND}\n"
                        + diff[:3000])


def test_markdown_table_has_one_row_per_field_and_the_readme_writer(tmp_path, capsys):
  rows = [r for r in configdocs.markdown_table().splitlines() if r.startswith("| `--")]
  assert [r.split("`")[1] for r in rows] == ["--" + d.name for d in configdocs.flag_docs()]
  assert ("| `--disc.gradient_penalty` | float >= 0 | `0.0` | coefficient of (\\|grad g\\| - 1)^2 "
          "at interpolates (0: none) |") in rows
  assert ("| `--reward.standardize` | `true`, `false` | `false` | measure each slice") in \
      configdocs.markdown_table()
  f = tmp_path / "README.md"
  f.write_text(f"# x\n\n{configdocs.README_START}\n| stale |\n{configdocs.README_END}\n\ntail\n")
  assert configdocs.main(["--readme", str(f)]) == 0
  assert f.read_text() == (f"# x\n\n{configdocs.README_START}\n{configdocs.markdown_table()}"
                           f"{configdocs.README_END}\n\ntail\n")
  assert configdocs.main(["--readme", str(f)]) == 0 and "already current" in capsys.readouterr().out
  f.write_text("no markers\n")
  with pytest.raises(SystemExit) as e:
    configdocs.main(["--readme", str(f)])
  assert e.value.code == 2 and "has no <!-- config-table:start -->" in capsys.readouterr().err


def test_validate_names_env_and_backend_by_their_short_flags():
  cfg = config.TrainConfig()
  with pytest.raises(config.ConfigError, match=r"^unknown env 'pong'; valid: ant, "):
    validation.validate(dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, name="pong")))
  with pytest.raises(config.ConfigError, match=r"^unknown disc.activation 'gelu'"):
    validation.validate(dataclasses.replace(cfg, disc=dataclasses.replace(cfg.disc,
                                                                          activation="gelu")))


def test_every_bounded_field_is_checked_from_its_metadata():
  """validate's one loop checks the bounds in every field's metadata ("minimum",
  "exclusive_minimum", "maximum", "finite"): a value just outside them is refused, by name,
  and --help / README's table show them."""
  keys = ("minimum", "exclusive_minimum", "maximum", "finite")
  bounded = [leaf for leaf in config.leaf_fields(config.TrainConfig())
             if any(k in leaf.field.metadata for k in keys)]
  assert len(bounded) > 40
  docs = {d.name: d for d in configdocs.flag_docs()}
  for leaf in bounded:
    meta = leaf.field.metadata
    if "maximum" in meta:
      bad = meta["maximum"] + 0.5
    elif "minimum" in meta:
      bad = meta["minimum"] - 1
    elif "exclusive_minimum" in meta:
      bad = meta["exclusive_minimum"]
    else:
      bad = float("nan")
    section, _, name = leaf.name.rpartition(".")
    d = {section: {name: (bad,) if isinstance(leaf.value, tuple) else bad}} if section else \
        {name: bad}
    cfg = config.config_from_dict(d)
    with pytest.raises(config.ConfigError, match=r"^(every entry of )?" + leaf.name.replace(
        ".", r"\.") + " must be "):
      validation.validate(cfg)
    assert docs[leaf.name].bounds and docs[leaf.name].bounds in docs[leaf.name].values
  assert docs["sac.discount"].values == "float in [0, 1]"
  assert docs["disc.hidden"].values == "ints >= 1, comma-separated"
  assert docs["sac.alpha_lr"].values == "float > 0 or none"
  assert docs["reward.scale"].values == "finite float"


def test_compile_cache_directory_precedence(tmp_path):
  """--no-compile-cache, then --compile-cache DIR, then $SWIL_COMPILE_CACHE ("" = off), then
  JAX's own $JAX_COMPILATION_CACHE_DIR, then $XDG_CACHE_HOME/swil_jax/jax (~/.cache/...)."""
  env = {"SWIL_COMPILE_CACHE": "/a", "JAX_COMPILATION_CACHE_DIR": "/b", "XDG_CACHE_HOME": "/x"}
  assert cli.compile_cache_dir("/d", True, env) is None
  assert cli.compile_cache_dir("/d", False, env) == "/d"
  assert cli.compile_cache_dir(None, False, env) == "/a"
  assert cli.compile_cache_dir(None, False, dict(env, SWIL_COMPILE_CACHE="")) is None
  del env["SWIL_COMPILE_CACHE"]
  assert cli.compile_cache_dir(None, False, env) == "/b"
  del env["JAX_COMPILATION_CACHE_DIR"]
  assert cli.compile_cache_dir(None, False, env) == "/x/swil_jax/jax"
  assert cli.compile_cache_dir(None, False, {"HOME": str(tmp_path)}).endswith(
      "/.cache/swil_jax/jax")
  with pytest.raises(config.ConfigError, match="--compile-cache needs a directory"):
    cli.compile_cache_dir("", False, env)
  ns = cli.build_parser().parse_args(["--compile-cache", "/c", "--no-compile-cache"])
  assert (ns.compile_cache, ns.no_compile_cache) == ("/c", True)
