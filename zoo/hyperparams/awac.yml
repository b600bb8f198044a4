# rl_zoo3 hyperparameter schema, keyed by env id. `n_timesteps` counts gradient steps for offline AWAC.
# `dataset` is our extension (rl_zoo3 would pass unknown keys to the model): how to build the offline
# Minari dataset the model trains on; `crowdswitch train` and `python -m sb3_crowdswitch.zoo` resolve it.
crowdsim/SquareCrossing-v0:
  policy: MultiInputPolicy
  n_timesteps: 2500      # longer runs drift: 5000 steps gave 8.46 s, 7500 gave 8.84 +- 1.87 s (docs/datasets.md)
  learning_rate: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  awac_lambda: 0.1        # small: rewards are O(1) and advantages O(0.1); lambda 1 would be almost plain BC
  advantage: clipped      # the paper's W = max(0, Q(s,a) - Q(s,a_hat))
  weighting: exp
  max_weight: 100.0
  dataset:
    n_episodes: 200       # the paper's 200 square-crossing episodes
    behavior: default     # per-episode mixture of ORCA and straight line with N(0, 0.1) action noise
    seed: 2000            # CrowdNav's training cases
