"""The named presets: nested dicts of config overrides (`config.config_from_dict` reads them).

`--preset NAME` (swil_jax/cli.py) merges PRESETS[NAME] over the env preset PRESETS[<env>]
(`config.merge`); experiments/ build their configs the same way. Every key is a
`config.TrainConfig` field: `config_from_dict` refuses any other.
"""
from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    # GPU presets: the defaults (1M steps, UTD 1, batch 256, disc every 100 env steps, SxA;
    # the SWIL settings of "authors" with unit atom weights) with 128 parallel envs on MJX.
    "ant": {"env": {"name": "ant"}, "num_envs": 128},
    "halfcheetah": {"env": {"name": "halfcheetah"}, "num_envs": 128},
    "hopper": {"env": {"name": "hopper"}, "num_envs": 128},
    "humanoid": {"env": {"name": "humanoid"}, "num_envs": 128},
    "walker2d": {"env": {"name": "walker2d"}, "num_envs": 128},
    # GPU table runs (experiments/table1.py --preset fast): the paper's replay ratio
    # (UTD 1 x batch 256 = 256 samples per env step) as UTD 0.25 x batch 1024, i.e. 4x
    # fewer sequential SAC updates; eval every 100k steps.
    "fast": {"utd_ratio": 0.25, "sac": {"batch_size": 1024}, "eval_every": 100_000},
    # The SWIL authors' pipeline (REFERENCES.md, iov9000/leanrl at 0f6d888): BCE surrogate
    # with expert labelled 0, one bounded (tanh) projection, right-neighbour reward with
    # 1/n atom weights computed once at collection and stored, no reward standardization,
    # alpha at the q lr, actor every 2nd SAC update, UTD 1.
    "authors": {"disc": {"loss": "bce", "expert_label": 0, "bounded": True, "num_slices": 1},
                "reward": {"rule": "right", "atom_weight": "1/n", "relabel": False,
                           "standardize": False},
                "sac": {"alpha_lr": None, "policy_delay": 2}, "utd_ratio": 1.0},
    # SWIL with the max-SW discriminator loss on 10 unbounded slices, the nearest rule,
    # standardized slices, SAC batches relabelled with the current atoms, alpha lr 3e-4, no
    # policy delay: the configuration of the probe learning checks
    # (tests/test_learning_check.py) and of the ablation's max-sw rows; on hopper it
    # imitates less reliably than the defaults (README, "Does it imitate?").
    "max-sw": {"disc": {"loss": "max_sw", "expert_label": 1, "bounded": False,
                              "num_slices": 10},
                     "reward": {"rule": "nearest", "relabel": True, "standardize": True},
                     "sac": {"alpha_lr": 3e-4, "policy_delay": 1}},
    # CPU-sized: finishes in minutes on 2 cores and shows learning.
    "cpu": {"env": {"backend": "positional"}, "num_envs": 16, "total_steps": 60_000,
            "utd_ratio": 0.25, "learning_starts": 2_000, "buffer_size": 100_000,
            "log_every": 4_000, "eval_every": 8_000, "checkpoint_every": 20_000,
            "eval_episodes": 4},
    # SWIL that imitates in ~2 min on a CPU, with controls that fail: the probe
    # env point_goal (swil_jax/probe.py; its 4 scripted demos ship in data/point_goal),
    # 9000 env steps, and the authors' pipeline changed where it failed on this probe:
    # the Kantorovich-potential reward on standardized, unbounded slices with unit
    # weights, the state space X = S, and a projection-net update every 4 env steps.
    # tests/test_learning_check.py runs it with 128 x 128 SAC nets (probe.swil_check_config).
    "probe": {"env": {"name": "point_goal", "backend": "positional", "episode_length": 50},
              "algo": "swil", "num_demos": 4, "num_envs": 4, "total_steps": 9000,
              "learning_starts": 256, "log_every": 500, "eval_every": 500,
              "checkpoint_every": 3000, "eval_episodes": 8, "buffer_size": 10_000,
              "utd_ratio": 1.0,
              "sac": {"batch_size": 64, "alpha_lr": None, "policy_delay": 2},
              "disc": {"batch_size": 64, "loss": "bce", "expert_label": 0, "bounded": False,
                       "num_slices": 1, "update_every": 4},
              "reward": {"num_atoms": 64, "form": "potential", "space": "s",
                         "standardize": True, "atom_weight": "unit", "rule": "right",
                         "relabel": False}},
}
