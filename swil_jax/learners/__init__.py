"""The learners: each builds one seed's `pipeline.Pipeline` from (cfg, env, eval_env, reward).

  offpolicy  `make_train`: the SAC scan (collect, SAC updates, imitation updates); the
             learner of the algorithms whose `learner` is "offpolicy" in
             `config.ALGORITHM_TABLE`
  ppo        the PPO learner of GAIL-PPO
  bc         behavioural cloning

Nothing is imported here. From the rewards a learner imports only `rewards.interface`,
never the registry (tests/test_imports.py). docs/architecture.md has the layers.
"""
