# rl_zoo3 hyperparameter schema, keyed by env id: online TQC (sb3-contrib) on the paper's training scenario.
#   python -m rl_zoo3.train --algo tqc --env crowdsim/SquareCrossing-v0 --gym-packages crowdsim -conf zoo/hyperparams/tqc.yml
# policy_kwargs is evaluated by rl_zoo3 (its schema): importlib.import_module reaches our graph extractor
# without extra --gym-packages. ProgressReward adds 1 per metre towards the goal (the sparse CrowdNav reward
# alone is almost never reached by exploration); evaluation reads the env's own is_success.
# Budget (15 minutes on two cores): the 20,000 env steps took 245 s wall (228 s CPU) on one torch thread
# of the 2-core machine, with a SAC run on the other core. Deterministic success on the 500 square-crossing
# test cases: 0.954 (seed 0; docs/agents.md).
crowdsim/SquareCrossing-v0:
  policy: MultiInputPolicy
  n_timesteps: 20000
  learning_rate: 1.0e-3
  buffer_size: 100000
  batch_size: 128
  learning_starts: 1000
  gamma: 0.95
  tau: 0.02
  train_freq: 4
  gradient_steps: 2
  ent_coef: auto_0.1
  env_wrapper:
    - sb3_crowdswitch.rewards.ProgressReward: {weight: 1.0}
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  policy_kwargs: "dict(features_extractor_class=importlib.import_module('sb3_crowdswitch.extractors').RelationalGraphExtractor, net_arch=[128, 128], n_quantiles=25, n_critics=2)"
  top_quantiles_to_drop_per_net: 2
