# rl_zoo3 hyperparameter schema, keyed by env id: online PPO on the paper's training scenario.
#   python -m rl_zoo3.train --algo ppo --env crowdsim/SquareCrossing-v0 --gym-packages crowdsim -conf zoo/hyperparams/ppo.yml
# 8 envs side by side: PPO's rollouts are cheap next to its updates, and more envs decorrelate a batch.
# policy_kwargs is evaluated by rl_zoo3 (its schema): importlib.import_module reaches our graph extractor
# without extra --gym-packages. ProgressReward adds 1 per metre towards the goal (the sparse CrowdNav reward
# alone is almost never reached by exploration); evaluation reads the env's own is_success.
# Budget (15 minutes on two cores): 200,000 env steps (8 envs) took 198 s wall on one torch thread of the
# loaded 2-core machine (load average 8-11), an upper bound of its CPU time. Deterministic success on the
# 500 square-crossing test cases: 0.904 (seed 0; docs/agents.md).
crowdsim/SquareCrossing-v0:
  policy: MultiInputPolicy
  n_timesteps: 200000
  n_envs: 8
  n_steps: 256
  batch_size: 256
  n_epochs: 5
  learning_rate: 3.0e-4
  gamma: 0.95
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  env_wrapper:
    - sb3_crowdswitch.rewards.ProgressReward: {weight: 1.0}
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  policy_kwargs: "dict(features_extractor_class=importlib.import_module('sb3_crowdswitch.extractors').RelationalGraphExtractor, net_arch=[64, 64])"
